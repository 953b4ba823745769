//! Helpers shared by the integration tests: each test file that needs them says `mod common;`
//! (Cargo builds every `tests/*.rs` as its own crate; this folder is not a test of its own).

// Each test crate uses a subset of these.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use robust_wam::wam::fastwam::fixture::FixtureCase;

/// `tests/fixtures/<topic>` in this checkout.
pub fn fixture_dir(topic: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(topic)
}

/// `tests/fixtures/<topic>/<name>` in this checkout.
pub fn fixture(topic: &str, name: &str) -> PathBuf {
    fixture_dir(topic).join(name)
}

/// A case of the FastWAM reference fixture (`tests/fixtures/fastwam/<case>.{json,safetensors}`).
pub fn fastwam_case(case: &str) -> FixtureCase {
    FixtureCase::load(&fixture_dir("fastwam"), case)
        .unwrap_or_else(|e| panic!("FastWAM fixture case {case}: {e}"))
}

/// `max |a − b|` over all elements, compared in f32; the shapes must be equal.
pub fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let f = |t: &Tensor| t.to_dtype(DType::F32).expect("cast to f32");
    (f(a) - f(b))
        .and_then(|d| d.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>())
        .expect("max |a − b|")
}

/// Copy the folder `from` to `to`, recursively (e.g. a fixture to break in a temp dir).
pub fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let (src, dst) = (entry.path(), to.join(entry.file_name()));
        if src.is_dir() {
            copy_dir(&src, &dst)?;
        } else {
            std::fs::copy(&src, &dst)?;
        }
    }
    Ok(())
}

/// One prompt of `tests/fixtures/umt5/prompts.json` (the fixture README lists the fields).
#[derive(Debug, Clone, serde::Deserialize)]
pub struct PromptCase {
    /// The templated prompt, before cleaning.
    pub prompt: String,
    /// After FastWAM's whitespace cleaning.
    pub cleaned: String,
    /// Tokens before truncation, `</s>` included.
    pub n_tokens_before_truncation: usize,
    /// Tokens kept (`mask.sum()`).
    pub n_valid: usize,
    /// Whether the prompt was cut to 127 + `</s>`.
    pub truncated: bool,
    /// The reference's cache file name.
    pub cache_file: String,
    /// The cache file's zip records, in order.
    pub cache_zip_entries: Vec<String>,
    /// Elements in the batch storage the cached context is a view of.
    pub cache_context_storage_numel: usize,
    /// The cached context's storage offset.
    pub cache_context_storage_offset: usize,
    /// The cached mask's storage offset.
    pub cache_mask_storage_offset: usize,
}

/// The prompts of the umT5 fixture, in batch order.
pub fn prompt_cases() -> Result<Vec<PromptCase>, Box<dyn std::error::Error>> {
    let path = fixture("umt5", "prompts.json");
    let text = std::fs::read_to_string(&path)?;
    Ok(serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?)
}

/// The `robust-wam` binary, run from the checkout's root.
pub fn bin() -> std::process::Command {
    let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_robust-wam"));
    c.current_dir(env!("CARGO_MANIFEST_DIR"));
    c
}

/// Assert that a command succeeded (printing its stdout and stderr otherwise); its stdout.
pub fn ok(o: &std::process::Output, what: &str) -> String {
    let out = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(
        o.status.success(),
        "{what} failed:\n{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    out
}

/// `extract-targets` of the committed MetaWorld image dataset with the tiny DINOv3 into `out`.
pub fn extract_tiny_targets(out: &Path) {
    let o = bin()
        .args([
            "extract-targets",
            "--dataset",
            "tests/fixtures/datasets/mw-v30-image",
            "--teacher",
            "tests/fixtures/dinov3/tiny_a",
            "--progress",
            "none",
            "--out",
        ])
        .arg(out)
        .output()
        .unwrap();
    ok(&o, "extract-targets");
}

/// `finetune --config configs/robust_tiny.yaml --progress none`, one `--set` per entry of `sets`,
/// then `extra` arguments.
pub fn finetune_tiny(sets: &[String], extra: &[&str]) -> std::process::Output {
    finetune_tiny_cmd(sets, extra).output().unwrap()
}

/// `export --checkpoint RUN/checkpoints/last --out OUT`, then `extra` arguments.
pub fn export_last(run: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    bin()
        .args(["export", "--checkpoint"])
        .arg(run.join("checkpoints/last"))
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

/// Run `cmd` with a deadline: its output, or a panic (after killing it) when it runs past
/// `secs` seconds — a hang is a test failure, not a stuck CI job.
pub fn output_within(cmd: &mut std::process::Command, secs: u64) -> std::process::Output {
    use std::io::Read;
    use std::process::Stdio;
    use std::time::{Duration, Instant};
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: {e}"));
    let drain = |r: Option<Box<dyn Read + Send>>| {
        std::thread::spawn(move || {
            let mut v = vec![];
            if let Some(mut r) = r {
                let _ = r.read_to_end(&mut v);
            }
            v
        })
    };
    let out = drain(
        child
            .stdout
            .take()
            .map(|r| Box::new(r) as Box<dyn Read + Send>),
    );
    let err = drain(
        child
            .stderr
            .take()
            .map(|r| Box::new(r) as Box<dyn Read + Send>),
    );
    let deadline = Instant::now() + Duration::from_secs(secs);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            let e = String::from_utf8_lossy(&err.join().unwrap()).to_string();
            panic!("{what} hung: killed after {secs} s\nstderr so far:\n{e}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    std::process::Output {
        status,
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
    }
}

/// The `finetune --config configs/robust_tiny.yaml --progress none` command with one `--set`
/// per entry of `sets`, then `extra` arguments (not started).
pub fn finetune_tiny_cmd(sets: &[String], extra: &[&str]) -> std::process::Command {
    let mut c = bin();
    c.args([
        "finetune",
        "--config",
        "configs/robust_tiny.yaml",
        "--progress",
        "none",
    ]);
    for s in sets {
        c.args(["--set", s]);
    }
    c.args(extra);
    c
}

/// The training-time model of a run's last checkpoint (its WAM + queries placed by the run's
/// config, in `dtype`) as a policy, with the run's policy.json.
pub fn training_time_policy(run: &Path, dtype: DType) -> robust_wam::policy::Policy {
    use candle_core::Device;
    use robust_wam::policy::{Policy, PolicyOptions, PolicySpec};
    use robust_wam::robust::RobustParams;
    use robust_wam::train::config::FinetuneConfig;
    use std::collections::{BTreeMap, HashMap};

    let cfg = FinetuneConfig::load(&run.join("config.yaml"), &[]).unwrap();
    let ck = run.join("checkpoints/last/model.safetensors");
    let all: BTreeMap<String, Tensor> = candle_core::safetensors::load(&ck, &Device::Cpu)
        .unwrap()
        .into_iter()
        .collect();
    let wam: HashMap<String, Tensor> = all
        .iter()
        .filter(|(k, _)| !k.starts_with("robust_wam."))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let spec = PolicySpec::read(&run.join("policy.json")).unwrap();
    let model = robust_wam::wam::policy_model(
        &spec,
        &run.join("model_config.yaml"),
        wam,
        &ck,
        &spec.vae,
        &Device::Cpu,
        dtype,
    )
    .unwrap();
    let p = RobustParams::from_tensors(&all, &cfg.robust, model.action_width(), dtype).unwrap();
    let extra = p.extra_tokens(&cfg.robust, model.horizon()).unwrap();
    Policy::assemble(
        model,
        Some(extra),
        spec,
        run,
        &Device::Cpu,
        &PolicyOptions::default(),
    )
    .unwrap()
}

/// The Python interpreter of the venv that `make deps` builds (with openpi-client); fails
/// loudly when it is missing.
pub fn venv_python() -> PathBuf {
    if let Some(p) = std::env::var_os("ROBUST_WAM_SERVE_PYTHON") {
        return PathBuf::from(p);
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-serve/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run `make deps` (it creates .venv-serve with openpi-client from PyPI)",
        p.display()
    );
    p
}

/// `serve --port 0 --checkpoint EX` driven by the stock openpi-client
/// (tests/serve_openpi_client.py, model mode, cameras corner + gripper); the first served chunk
/// (`n_values` numbers) must equal `robust-wam predict` on the same images, state and prompt;
/// then Ctrl-C stops the server cleanly.
pub fn serve_matches_predict(python: &Path, ex: &Path, tmp: &Path, n_values: usize) {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};
    let mut server = bin()
        .args(["serve", "--port", "0", "--checkpoint"])
        .arg(ex)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(server.stdout.take().unwrap());
    let mut first = String::new();
    stdout.read_line(&mut first).unwrap();
    let port: u16 = first
        .split("ws://")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|a| a.rsplit(':').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no address in the first line {first:?}"));
    let stderr = server.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut s = String::new();
        std::io::Read::read_to_string(&mut BufReader::new(stderr), &mut s).unwrap();
        s
    });

    let dump = tmp.join("dump");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/serve_openpi_client.py");
    let client = Command::new(python)
        .args([script, "127.0.0.1", &port.to_string(), "model"])
        .arg(&dump)
        .output()
        .unwrap();

    // Ctrl-C: a clean stop with exit status 0.
    let _ = Command::new("kill")
        .args(["-INT", &server.id().to_string()])
        .status();
    let status = server.wait().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stdout, &mut rest).unwrap();
    let log = log.join().unwrap();
    ok(&client, "the openpi-client script");
    eprintln!("{}", String::from_utf8_lossy(&client.stdout));
    assert!(
        status.success(),
        "serve exited with {status}:\n{first}{rest}\n{log}"
    );
    assert!(rest.contains("policy ready"), "{rest}");
    assert!(log.contains("server stopped"), "{log}");
    assert!(log.contains("total"), "no per-request latency line:\n{log}");

    // The served chunk equals `robust-wam predict` on the same input.
    let obs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dump.join("obs.json")).unwrap()).unwrap();
    let state: Vec<String> = obs["state"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| format!("{}", v.as_f64().unwrap() as f32))
        .collect();
    let pred = tmp.join("predict.json");
    let mut c = bin();
    c.args(["predict", "--checkpoint"]).arg(ex);
    for cam in ["observation.images.corner", "observation.images.gripper"] {
        c.arg("--image").arg(format!(
            "{cam}={}",
            dump.join(format!("{cam}.png")).display()
        ));
    }
    c.args([
        "--state",
        &state.join(","),
        "--prompt",
        obs["prompt"].as_str().unwrap(),
    ])
    .arg("--out")
    .arg(&pred);
    ok(&c.output().unwrap(), "predict");
    let p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&pred).unwrap()).unwrap();
    let flat = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|r| {
                r.as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
            })
            .collect()
    };
    let served = flat(&obs["actions"]);
    let predicted = flat(&p["actions"]);
    assert_eq!(served.len(), n_values);
    assert_eq!(
        served, predicted,
        "serve and predict disagree on the same input"
    );
}
