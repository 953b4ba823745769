//! `robust-wam serve` end to end with a real checkpoint: extract-targets (tiny DINOv3) →
//! finetune (tiny config, 1 step) → export → `serve --port 0`, driven by the stock openpi-client
//! (tests/serve_openpi_client.py, model mode). The first served chunk is compared with
//! `robust-wam predict` on the same images, state and prompt (same seed): they must be equal.
//! Then Ctrl-C (SIGINT) stops the server cleanly.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use common::{
    bin, export_last, extract_tiny_targets, finetune_tiny, ok, serve_matches_predict, venv_python,
};

mod common;

fn export(tmp: &Path) -> PathBuf {
    let tg = tmp.join("targets");
    extract_tiny_targets(&tg);
    let run = tmp.join("run");
    let o = finetune_tiny(
        &[
            format!("data.targets={}", tg.display()),
            format!("train.output_dir={}", run.display()),
            "train.steps=1".into(),
            "train.save_every=1".into(),
        ],
        &[],
    );
    ok(&o, "finetune");
    let ex = tmp.join("export");
    ok(&export_last(&run, &ex, &[]), "export");
    ex
}

#[test]
fn serve_a_real_export_to_the_stock_openpi_client() {
    let python = venv_python();
    let tmp = tempfile::tempdir().unwrap();
    let ex = export(tmp.path());

    serve_matches_predict(&python, &ex, tmp.path(), 8 * 4);
}

/// `serve --config`: the base model of a finetune config (random init for robust_tiny), driven
/// by a Rust websocket client; the same observation twice gives the same chunk, the metadata
/// names the config, and `--checkpoint` with `--config` is refused.
#[test]
fn serve_the_base_model_of_a_config() {
    use rmpv::Value;
    use robust_wam::serve::codec::{decode_observation, encode};
    use robust_wam::serve::{DType, NdArray};
    use tungstenite::Message;

    let both = bin()
        .args([
            "serve",
            "--checkpoint",
            "x",
            "--config",
            "configs/robust_tiny.yaml",
        ])
        .output()
        .unwrap();
    assert!(!both.status.success());
    let err = String::from_utf8_lossy(&both.stderr);
    assert!(
        err.contains("--config") && err.contains("cannot be used with"),
        "{err}"
    );
    let neither = bin().args(["serve", "--port", "0"]).output().unwrap();
    assert!(!neither.status.success());

    let mut server = bin()
        .args([
            "serve",
            "--port",
            "0",
            "--config",
            "configs/robust_tiny.yaml",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(server.stdout.take().unwrap());
    let mut first = String::new();
    stdout.read_line(&mut first).unwrap();
    assert!(first.contains("(base model)"), "{first}");
    let addr = first
        .split("ws://")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .unwrap_or_else(|| panic!("no address in the first line {first:?}"))
        .to_string();
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    let read = |ws: &mut tungstenite::WebSocket<_>| loop {
        match ws.read().unwrap() {
            Message::Binary(b) => return decode_observation(&b).unwrap(),
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("expected a binary frame, got {other:?}"),
        }
    };
    let meta = read(&mut ws);
    assert!(
        meta["checkpoint"]
            .as_str()
            .is_some_and(|c| c.contains("robust_tiny.yaml") && !c.contains('/')),
        "{:?}",
        meta["checkpoint"]
    );
    let img = |v: u8| {
        NdArray::new(DType::U8, vec![64, 64, 3], vec![v; 64 * 64 * 3])
            .unwrap()
            .to_value()
    };
    let state: Vec<f32> = (0..18).map(|i| i as f32 * 0.1).collect();
    let req = encode(&Value::Map(vec![
        (Value::from("observation/image"), img(40)),
        (Value::from("observation/wrist_image"), img(200)),
        (
            Value::from("observation/state"),
            NdArray::from_f32(vec![18], &state).unwrap().to_value(),
        ),
        (Value::from("prompt"), Value::from("reach the goal")),
    ]));
    let mut chunks = vec![];
    for _ in 0..2 {
        ws.send(Message::binary(req.clone())).unwrap();
        let resp = read(&mut ws);
        let a = resp["actions"].as_array().expect("actions").clone();
        assert_eq!(a.shape(), [8, 4]);
        let v = a.to_f32_vec();
        assert!(v.iter().all(|x| x.is_finite()), "{v:?}");
        chunks.push(v);
    }
    assert_eq!(
        chunks[0], chunks[1],
        "same observation, same seed, different chunks"
    );
    ws.close(None).ok();
    let _ = Command::new("kill")
        .args(["-INT", &server.id().to_string()])
        .status();
    assert!(server.wait().unwrap().success());
}
