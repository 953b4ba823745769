//! `loss_curve.png`: the run's curves from `metrics.jsonl` — total, video, action and the
//! λ-free align loss per training step, and the evaluation's `eval_action_mse` /
//! `eval_action_mse_first` at its steps — drawn with [`crate::plot::line_chart`] (title, axes
//! with ticks and labels, legend; log y axis by default, `train.loss_curve_log_y: false` for a
//! linear one).

use super::run::RunDir;
use super::TrainError;

/// The curves drawn: `(metrics.jsonl key, legend name, from eval lines)`.
pub const CURVES: &[(&str, &str, bool)] = &[
    ("loss", "total loss", false),
    ("loss_video", "video loss (λ-weighted)", false),
    ("loss_action", "action loss (λ-weighted)", false),
    ("loss_align", "align loss L_align (λ-free)", false),
    ("eval_action_mse", "eval action MSE", true),
    ("eval_action_mse_first", "eval first-step MSE", true),
];

/// The series of `metrics` (objects with `step`; eval lines have `"kind": "eval"`): one per
/// [`CURVES`] entry that has a point, and after the total loss its trailing mean over [`SMOOTH`]
/// logged steps. On a log axis, points ≤ 0 are left out (the baseline's align loss is 0), and a
/// series without a point left is dropped.
pub fn series(metrics: &[serde_json::Value], log_y: bool) -> Vec<(String, Vec<(f64, f64)>)> {
    let mut out = raw_series(metrics, log_y);
    // the total loss of single steps is noisy (flow-matching draws t per sample): its trend
    if let Some((_, total)) = out
        .first()
        .filter(|(n, p)| n == CURVES[0].1 && p.len() >= 2 * SMOOTH)
    {
        let mean: Vec<(f64, f64)> = (SMOOTH - 1..total.len())
            .map(|i| {
                let w = &total[i + 1 - SMOOTH..=i];
                (
                    total[i].0,
                    w.iter().map(|p| p.1).sum::<f64>() / SMOOTH as f64,
                )
            })
            .collect();
        out.insert(
            1,
            (format!("total loss, mean of {SMOOTH} logged steps"), mean),
        );
    }
    out
}

/// The trailing window of the smoothed total loss (drawn once at least twice as many training
/// lines are logged).
pub const SMOOTH: usize = 10;

fn raw_series(metrics: &[serde_json::Value], log_y: bool) -> Vec<(String, Vec<(f64, f64)>)> {
    CURVES
        .iter()
        .filter_map(|(key, name, eval)| {
            let pts: Vec<(f64, f64)> = metrics
                .iter()
                .filter(|m| (m["kind"].as_str() == Some("eval")) == *eval)
                .filter_map(|m| Some((m["step"].as_f64()?, m[*key].as_f64()?)))
                .filter(|(_, v)| v.is_finite() && (!log_y || *v > 0.0))
                .collect();
            (!pts.is_empty()).then(|| (name.to_string(), pts))
        })
        .collect()
}

/// Write `RUN/loss_curve.png` from `RUN/metrics.jsonl` (atomically); no file while nothing is
/// logged yet.
pub fn write_loss_curve(run: &RunDir, log_y: bool) -> Result<(), TrainError> {
    let s = series(&run.read_metrics(), log_y);
    if s.is_empty() {
        return Ok(());
    }
    let path = run.root().join("loss_curve.png");
    let name = run
        .root()
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    crate::plot::line_chart(
        &path,
        &format!("{name}: training losses"),
        "optimiser step",
        if log_y { "loss (log scale)" } else { "loss" },
        &s,
        log_y,
    )
    .map_err(|e| TrainError::Data(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_split_training_and_eval_lines_and_drop_zeros_on_a_log_axis() {
        let m: Vec<serde_json::Value> = vec![
            serde_json::json!({"step": 1, "loss": 2.0, "loss_video": 1.0, "loss_action": 1.0, "loss_align": 0.0}),
            serde_json::json!({"step": 2, "loss": 1.5, "loss_video": 0.8, "loss_action": 0.7, "loss_align": 0.0}),
            serde_json::json!({"step": 2, "kind": "eval", "eval_action_mse": 0.3, "eval_action_mse_first": 0.1}),
        ];
        let s = series(&m, true);
        let names: Vec<&str> = s.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(
            names,
            [
                "total loss",
                "video loss (λ-weighted)",
                "action loss (λ-weighted)",
                "eval action MSE",
                "eval first-step MSE"
            ]
        );
        assert_eq!(s[0].1, [(1.0, 2.0), (2.0, 1.5)]);
        assert_eq!(s[3].1, [(2.0, 0.3)]);
        // 20 logged steps: the trailing mean of the total loss follows it
        let long: Vec<serde_json::Value> = (1..=20)
            .map(|i| serde_json::json!({"step": i, "loss": i as f64}))
            .collect();
        let s2 = series(&long, true);
        assert_eq!(s2[1].0, "total loss, mean of 10 logged steps");
        assert_eq!(s2[1].1.len(), 11);
        assert_eq!(s2[1].1[0], (10.0, 5.5));
        assert_eq!(s2[1].1[10], (20.0, 15.5));
        // a linear axis keeps the zero align loss
        assert!(series(&m, false)
            .iter()
            .any(|(n, p)| n.starts_with("align") && p.len() == 2));
    }
}
