//! Continuous flow matching with a shifted σ schedule (FastWAM's
//! `WanContinuousFlowMatchScheduler`): training-time draw, noising, target, the bell-shaped
//! training weight and the Euler inference schedule.

/// The shift map `φ_s(u) = s·u / (1 + (s−1)·u)`, in float32 as the reference computes it.
pub fn shift_sigma(u: f32, shift: f32) -> f32 {
    shift * u / (1.0 + (shift - 1.0) * u)
}

/// A flow-matching schedule with shift `s` over `num_train_timesteps` (1000) levels.
#[derive(Debug, Clone, Copy)]
pub struct FlowSchedule {
    /// The σ shift `s`.
    pub shift: f32,
    /// `t = σ · num_train_timesteps`.
    pub num_train_timesteps: f32,
    y_min: f64,
    norm_const: f64,
}

impl FlowSchedule {
    /// Build the schedule and precompute the training-weight constants from the float64 grid
    /// `u_k = 1 − k/1000`, `t_k = 1000·φ_s(u_k)`: `y_min = min y(t_k)`, `c = mean(y(t_k) − y_min)`.
    pub fn new(shift: f32, num_train_timesteps: usize) -> Self {
        let n = num_train_timesteps;
        let s = shift as f64;
        let ys: Vec<f64> = (0..n)
            .map(|k| {
                let u = 1.0 - k as f64 / n as f64;
                let t = n as f64 * s * u / (1.0 + (s - 1.0) * u);
                bell(t, n as f64)
            })
            .collect();
        let y_min = ys.iter().cloned().fold(f64::INFINITY, f64::min);
        let norm_const = ys.iter().map(|y| y - y_min).sum::<f64>() / n as f64;
        Self {
            shift,
            num_train_timesteps: n as f32,
            y_min,
            norm_const,
        }
    }

    /// `(y_min, c)` of the training weight.
    pub fn weight_constants(&self) -> (f64, f64) {
        (self.y_min, self.norm_const)
    }

    /// Training timestep `t = 1000·φ_s(u)` from a uniform draw `u ∈ [0, 1)` (float32).
    pub fn training_t(&self, u: f32) -> f32 {
        shift_sigma(u, self.shift) * self.num_train_timesteps
    }

    /// σ of a timestep: `t / 1000`.
    pub fn sigma(&self, t: f32) -> f32 {
        t / self.num_train_timesteps
    }

    /// Bell-shaped training weight `w(t) = (y(t) − y_min)/(c + 1e−10)` with
    /// `y(t) = exp(−2((t−500)/1000)²)`, evaluated in float32; 0 at t=0 and t=1000.
    pub fn training_weight(&self, t: f32) -> f32 {
        let n = self.num_train_timesteps;
        let x = (t - n / 2.0) / n;
        let y = (-2.0 * x * x).exp();
        (y - self.y_min as f32) / (self.norm_const as f32 + 1e-10)
    }

    /// Euler inference schedule with `steps` steps: `u_i = linspace(1, 0, N+1)`, `σ_i = φ(u_i)`;
    /// returns `(timesteps t_i = 1000σ_i for i < N, deltas Δ_i = σ_{i+1} − σ_i)` (float32).
    pub fn inference_schedule(&self, steps: usize) -> (Vec<f32>, Vec<f32>) {
        let sigmas: Vec<f32> = (0..=steps)
            .map(|i| {
                let u = if steps == 0 {
                    1.0
                } else {
                    1.0 - i as f32 / steps as f32
                };
                shift_sigma(u, self.shift)
            })
            .collect();
        let ts = sigmas[..steps]
            .iter()
            .map(|s| s * self.num_train_timesteps)
            .collect();
        let ds = (0..steps).map(|i| sigmas[i + 1] - sigmas[i]).collect();
        (ts, ds)
    }
}

fn bell(t: f64, n: f64) -> f64 {
    let x = (t - n / 2.0) / n;
    (-2.0 * x * x).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_constants_match_reference() {
        let s5 = FlowSchedule::new(5.0, 1000);
        let (y_min, c) = s5.weight_constants();
        assert!((y_min - 0.6065306597126334).abs() < 1e-12);
        assert!((c - 0.18949555359518494).abs() < 1e-12);
        let (_, c3) = FlowSchedule::new(3.0, 1000).weight_constants();
        assert!((c3 - 0.21885695370135475).abs() < 1e-12);
        assert!(s5.training_weight(1000.0).abs() < 1e-6);
        assert!((s5.training_weight(500.0) - 2.076).abs() < 1e-3);
    }

    #[test]
    fn inference_schedule_matches_spec() {
        let (ts, ds) = FlowSchedule::new(5.0, 1000).inference_schedule(10);
        let want = [
            1000.0, 978.26, 952.38, 921.05, 882.35, 833.33, 769.23, 681.82, 555.56, 357.14,
        ];
        for (a, b) in ts.iter().zip(want) {
            assert!((a - b).abs() < 0.01, "{a} vs {b}");
        }
        assert!((ds.iter().sum::<f32>() + 1.0).abs() < 1e-6);
    }
}
