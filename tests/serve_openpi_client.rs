//! Interop: the stock `openpi-client` from PyPI (installed into `.venv-serve` by `make deps`)
//! drives our server, as openpi's LIBERO example does (tests/serve_openpi_client.py).
//!
//! The server here runs a LIBERO-shaped test double whose actions are a known function of the
//! observation, behind the real observation mapping ([`ObsMapping::libero`]), so the Python side
//! checks every value. The real checkpoint is driven by the same script in tests/serve_cli.rs.

use std::path::PathBuf;
use std::process::Command;
use std::thread;

use robust_wam::serve::{
    BoxError, ObsMapping, Observation, Response, ServeConfig, ServePolicy, Server,
};

/// The Python interpreter of the venv that `make deps` builds; fails loudly when it is missing.
pub fn venv_python() -> PathBuf {
    if let Some(p) = std::env::var_os("ROBUST_WAM_SERVE_PYTHON") {
        return PathBuf::from(p);
    }
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-serve/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run `make deps` (it creates .venv-serve with openpi-client from PyPI), \
         or set ROBUST_WAM_SERVE_PYTHON to a python that has openpi-client",
        p.display()
    );
    p
}

const H: usize = 10;
const A: usize = 7;

struct LiberoDouble {
    mapping: ObsMapping,
}

impl ServePolicy for LiberoDouble {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({
            "server": "robust-wam", "model": "test-double", "action_horizon": H,
            "action_dim": A, "state_dim": 8,
            "image_keys": ["observation/image", "observation/wrist_image"],
        })
    }

    fn infer(&self, obs: &Observation) -> Result<Response, BoxError> {
        let m = self.mapping.extract(obs, 8)?;
        let px = |cam: &str| f64::from(m.images[cam].get_pixel(0, 0).0[0]) / 255.0;
        let base = px("cam_a") + px("cam_b") + m.prompt.chars().count() as f64;
        let mut actions = Vec::with_capacity(H * A);
        for h in 0..H {
            for a in 0..A {
                actions.push((f64::from(m.state[a]) + 0.01 * h as f64 + base) as f32);
            }
        }
        Ok(Response {
            actions,
            horizon: H,
            action_dim: A,
            policy_timing: Default::default(),
        })
    }
}

#[test]
fn the_stock_openpi_client_drives_the_server() {
    let python = venv_python();
    let server = Server::bind("127.0.0.1:0", ServeConfig::default()).unwrap();
    let port = server.local_addr().port();
    let stop = server.shutdown_handle();
    let join = thread::spawn(move || {
        server.run(|| {
            let cams = vec!["cam_a".to_string(), "cam_b".to_string()];
            let mapping = ObsMapping::libero(&cams)?;
            mapping.validate(&cams)?;
            Ok::<_, BoxError>(LiberoDouble { mapping })
        })
    });
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/serve_openpi_client.py");
    let out = Command::new(&python)
        .args([script, "127.0.0.1", &port.to_string(), "echo"])
        .output()
        .unwrap_or_else(|e| panic!("running {}: {e}; run `make deps`", python.display()));
    stop.shutdown();
    join.join().unwrap().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "openpi-client script failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    let line = stdout.lines().last().unwrap_or("");
    let v: serde_json::Value =
        serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    assert_eq!(v["ok"], true);
    eprintln!("openpi-client: {line}");
}
