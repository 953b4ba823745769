//! The two tables GE-Act builds on the host in float32 — the RoPE angles (video §4.3, action
//! §5.2) and the timestep sinusoid (§2.1) — with the reference's exact float32 operation order
//! (shared/geact/ARCHITECTURE.md §2.7). Angles reach 10⁴·π/2 rad, where one float32 ulp is
//! ~1e-3 rad: an exact (float64) table would move the outputs by ~2e-4, over the 1e-4 parity
//! bar, so every step below rounds to float32 where torch does.

/// torch's CPU float32 `linspace(0, 1, n)`: `step = f32(1/(n−1))`; entry `i < n/2` is
/// `f32(i·step)`, the others `f32(1 − (n−1−i)·step)` with one rounding.
pub fn linspace01(n: usize) -> Vec<f32> {
    if n <= 1 {
        return vec![0.0; n];
    }
    let step = (1.0f32 / (n - 1) as f32) as f64;
    (0..n)
        .map(|i| {
            if i < n / 2 {
                (i as f64 * step) as f32
            } else {
                // the product of a small integer and an f32 is exact in f64, and so is 1 − it:
                // one rounding, as torch's fused multiply-add.
                (1.0 - (n - 1 - i) as f64 * step) as f32
            }
        })
        .collect()
}

/// `freq_k = (10000 ** linspace(0, 1, n)) · π / 2`, each operation in float32.
pub fn rope_freqs(n: usize) -> Vec<f32> {
    linspace01(n)
        .into_iter()
        .map(|x| {
            let p = 10000f64.powf(x as f64) as f32;
            (p * std::f32::consts::PI) / 2.0
        })
        .collect()
}

fn cos_sin(angle: f32) -> (f32, f32) {
    let a = angle as f64;
    (a.cos() as f32, a.sin() as f32)
}

/// `angle = freq · (2g − 1)` in float32.
fn angle(freq: f32, g: f32) -> f32 {
    freq * (g * 2.0 - 1.0)
}

/// The video RoPE tables `(cos, sin)`, each `[F·h·w, D]` row-major (token order (f, i, j), j
/// fastest): `D mod 6` identity channels first, then pair `3k + a` (a = frame, height, width)
/// at angle `freq_k·(2g_a − 1)`, each angle repeated for the two channels of its pair.
/// Grids: `g_f = ((f·f32(1/3.75))·1)/20`, `g_h = i·32·1/2048`, `g_w = j·32·1/2048`
/// (`rope_interpolation_scale = [1/(30/8), 32, 32]`, base 20 / 2048 / 2048, patch 1).
pub fn video_rope(frames: usize, height: usize, width: usize, dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = dim / 6;
    let pad = dim % 6;
    let freqs = rope_freqs(n);
    let s = frames * height * width;
    let mut cos = Vec::with_capacity(s * dim);
    let mut sin = Vec::with_capacity(s * dim);
    let scale_f = (1.0f64 / (30.0 / 8.0)) as f32;
    for f in 0..frames {
        let gf = ((f as f32 * scale_f) * 1.0) / 20.0;
        for i in 0..height {
            let gh = ((i as f32 * 32.0) * 1.0) / 2048.0;
            for j in 0..width {
                let gw = ((j as f32 * 32.0) * 1.0) / 2048.0;
                cos.extend(std::iter::repeat_n(1.0f32, pad));
                sin.extend(std::iter::repeat_n(0.0f32, pad));
                for &fk in &freqs {
                    for g in [gf, gh, gw] {
                        let (c, sn) = cos_sin(angle(fk, g));
                        cos.extend([c, c]);
                        sin.extend([sn, sn]);
                    }
                }
            }
        }
    }
    (cos, sin)
}

/// GE-Act's action RoPE base length (`ActionRotaryPosEmbed(base_seq_length=57)`).
pub const ACTION_ROPE_BASE: f32 = 57.0;

/// The action RoPE tables `(cos, sin)`, each `[positions.len(), Da]`: pair `k` (channels
/// 2k, 2k+1) of position `p` at `freq_k·(2·p/57 − 1)` with `n = Da/2` frequencies;
/// `None` is the identity rotation (angle 0, i.e. p = 28.5 — position 0 is *not* the identity).
pub fn action_rope(positions: &[Option<f32>], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = dim / 2;
    let freqs = rope_freqs(n);
    let mut cos = Vec::with_capacity(positions.len() * dim);
    let mut sin = Vec::with_capacity(positions.len() * dim);
    for p in positions {
        match p {
            None => {
                cos.extend(std::iter::repeat_n(1.0f32, 2 * n));
                sin.extend(std::iter::repeat_n(0.0f32, 2 * n));
            }
            Some(p) => {
                let g = *p / ACTION_ROPE_BASE;
                for &fk in &freqs {
                    let (c, s) = cos_sin(angle(fk, g));
                    cos.extend([c, c]);
                    sin.extend([s, s]);
                }
            }
        }
    }
    (cos, sin)
}

/// diffusers' `Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=0)`: `[N, 256]`
/// row-major, `[cos(t·ω_0..127), sin(t·ω_0..127)]` with
/// `ω_j = f32(exp(f32(f32(−ln 10⁴)·j) / 128))`, `angle = f32(t·ω_j)`.
pub fn timestep_features(ts: &[f32]) -> Vec<f32> {
    const HALF: usize = 128;
    let c = (-(10000f64.ln())) as f32;
    let omega: Vec<f32> = (0..HALF)
        .map(|j| (((c * j as f32) / HALF as f32) as f64).exp() as f32)
        .collect();
    let mut out = Vec::with_capacity(ts.len() * 2 * HALF);
    for &t in ts {
        let row: Vec<(f32, f32)> = omega.iter().map(|&w| cos_sin(t * w)).collect();
        out.extend(row.iter().map(|r| r.0));
        out.extend(row.iter().map(|r| r.1));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn linspace_matches_torch_kernel_shape() {
        let l = linspace01(5);
        assert_eq!(l, vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        let l = linspace01(341);
        assert_eq!(l[0], 0.0);
        assert_eq!(l[340], 1.0);
        assert!(l.windows(2).all(|w| w[1] > w[0]));
    }

    #[test]
    fn identity_rows_and_pairs() {
        let (c, s) = action_rope(&[None, Some(0.0)], 8);
        assert!(c[..8].iter().all(|&x| x == 1.0) && s[..8].iter().all(|&x| x == 0.0));
        // position 0 is not the identity: angle −freq_0 = −π/2 on pair 0
        assert!(c[8].abs() < 1e-6 && (s[8] + 1.0).abs() < 1e-6);
        assert_eq!(c[8], c[9]);
        let (vc, _) = video_rope(2, 2, 3, 32);
        assert_eq!(vc.len(), 12 * 32);
        assert_eq!(&vc[..2], &[1.0, 1.0]);
    }
}
