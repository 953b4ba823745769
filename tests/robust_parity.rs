//! The Robust-WAM objective (`robust::training_step`: queries through the WAM abstraction,
//! alignment head, cosine loss, combined loss, one backward) against the reference cases
//! `robust_training_loss` and `robust_ablation_no_temporal_pe`: every loss term, the per-query
//! cosines, `pred_action`, the head's predictions, every gradient (queries, head and all 139
//! base parameters) and the global gradient norm, at the README's suggested tolerances
//! (loss rtol 1e-5; gradients atol 1e-5 + rtol 1e-3), and all of them at the 1e-4 of
//! `robust-wam parity`.

use std::path::Path;

use robust_wam::wam::fastwam::fixture::Comparison;
use robust_wam::wam::fastwam::robust_fixture::run_case;

fn dir() -> &'static Path {
    Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/fastwam"
    ))
}

fn check(case: &str) {
    let res = run_case(dir(), case, 1e-4).unwrap();
    let bad: Vec<String> = res
        .iter()
        .filter(|c| !c.pass)
        .map(|c| format!("{} abs {:.3e} rel {:.3e}", c.name, c.max_abs, c.max_rel))
        .collect();
    assert!(bad.is_empty(), "{case} at 1e-4:\n{}", bad.join("\n"));
    // 3 robust + 139 base gradients + the global norm
    let grads = res.iter().filter(|c| c.name.starts_with("grad.")).count();
    assert_eq!(grads, 142, "{case}");
    for n in [
        "output.loss_total",
        "output.loss_video",
        "output.loss_action",
        "output.loss_align",
        "output.cos_per_query",
        "output.pred_action",
        "output.grad_global_norm",
        "grad.robust_wam.queries",
        "grad.robust_wam.align_head.weight",
        "grad.robust_wam.align_head.bias",
    ] {
        assert!(res.iter().any(|c| c.name == n), "{case}: {n} not compared");
    }
    // the README's tighter tolerances: losses rtol 1e-5, gradients atol 1e-5 + rtol 1e-3·max|ref|
    let strict = |c: &Comparison| {
        if c.name.starts_with("grad.") {
            c.max_abs <= 1e-5 || c.max_rel <= 1e-3
        } else if c.name.starts_with("output.loss") {
            c.max_rel <= 1e-5
        } else {
            true
        }
    };
    let loose: Vec<String> = res
        .iter()
        .filter(|c| !strict(c))
        .map(|c| format!("{} abs {:.3e} rel {:.3e}", c.name, c.max_abs, c.max_rel))
        .collect();
    assert!(
        loose.is_empty(),
        "{case} at the README tolerances:\n{}",
        loose.join("\n")
    );
    let worst = res.iter().map(|c| c.max_abs).fold(0f64, f64::max);
    eprintln!("{case}: {} tensors, worst abs {worst:.3e}", res.len());
}

#[test]
fn robust_training_loss_matches_the_reference() {
    check("robust_training_loss");
}

#[test]
fn ablation_no_temporal_pe_matches_the_reference() {
    check("robust_ablation_no_temporal_pe");
}

#[test]
fn unknown_case_is_named() {
    let e = run_case(dir(), "robust_nope", 1e-4)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("robust_nope") && e.contains("robust_training_loss"),
        "{e}"
    );
}
