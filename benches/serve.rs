//! `robust-wam serve` latency on CPU: `cargo bench --bench serve`.
//!
//! Request → actions round trip through the real server ([`Server`] + [`PolicyServer`], the
//! openpi websocket protocol, msgpack-numpy) driven by a Rust tungstenite client, against
//! [`Policy::infer`] called directly on the same observation by an identical policy built in
//! the same process. Round trips and direct calls are interleaved so machine load hits both
//! alike. The server overhead is `median round trip − median infer`; the target is
//! "≤ 5 ms or ≤ 2 % of infer, whichever is larger". Because load on a shared machine makes two
//! medians of ~equal calls differ by more than the overhead, it also prints the median of each
//! request's own round trip minus the `server_timing.infer_ms` the server reports for it
//! (everything but the model: websocket, msgpack-numpy both ways, observation mapping, queue).
//!
//! Policies are assembled in-process (`Policy::assemble`) from random seeded weights
//! (`FastWam::random`), the tiny fixture VAE (tests/fixtures/fastwam/vae_encode.safetensors, the
//! VaeConfig of configs/robust_tiny.yaml) and the text stand-in:
//! - `tiny`: configs/robust_tiny_model.yaml, 2 cameras 64×64, 18-d state, H = 8 × 4 actions,
//!   8 text tokens; once without queries and once with K = 8 Robust-WAM queries;
//! - `cpu`: configs/fastwam_bench_cpu.yaml (benches/fastwam.rs), 2 cameras 224×224 (latents
//!   [1,48,1,14,28]), 8-d state, H = 32 × 7 actions, 128 text tokens.
//!
//! `SERVE_BENCH_RUNS` (default 20 for tiny, 7 for cpu) requests after one warm-up;
//! `SERVE_BENCH_CONFIGS=tiny` (or `cpu`) runs one config.

use std::collections::BTreeMap;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::thread;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rmpv::Value;
use robust_wam::policy::{
    read_model_config, MinMax, Policy, PolicyInput, PolicyOptions, PolicySpec, TextSpec,
};
use robust_wam::serve::adapter::PolicyServer;
use robust_wam::serve::codec::{decode_observation, encode};
use robust_wam::serve::{Item, NdArray, ObsMapping, ServeConfig, Server};
use robust_wam::wam::fastwam::vae::VaeConfig;
use robust_wam::wam::fastwam::FastWam;
use robust_wam::wam::{ExtraActionTokens, WorldActionModel};
use tungstenite::{Message, WebSocket};

const CAMERAS: [&str; 2] = ["observation.images.corner", "observation.images.gripper"];
const SEED: u64 = 42;

/// One benchmark case.
struct Case {
    name: &'static str,
    config: &'static str,
    image: usize,
    queries: usize,
    default_runs: usize,
}

const CASES: [Case; 3] = [
    Case {
        name: "tiny",
        config: "configs/robust_tiny_model.yaml",
        image: 64,
        queries: 0,
        default_runs: 20,
    },
    Case {
        name: "tiny+K8",
        config: "configs/robust_tiny_model.yaml",
        image: 64,
        queries: 8,
        default_runs: 20,
    },
    Case {
        name: "cpu",
        config: "configs/fastwam_bench_cpu.yaml",
        image: 224,
        queries: 0,
        default_runs: 7,
    },
];

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tiny_vae() -> VaeConfig {
    VaeConfig {
        dim: 8,
        z_dim: 48,
        dim_mult: vec![1, 2, 4, 4],
        num_res_blocks: 2,
        temperal_downsample: vec![false, true, true],
    }
}

/// A policy with random seeded weights (init seed 0), so two calls build identical policies.
fn build(case: &Case) -> Policy {
    let device = Device::Cpu;
    let cfg_path = root().join(case.config);
    let mcfg = read_model_config(&cfg_path).expect("model config");
    let model = FastWam::random(&mcfg, 0, &device, DType::F32).expect("random FastWam");
    let extra = (case.queries > 0).then(|| {
        let d = model.action_width();
        let mut rng = StdRng::seed_from_u64(7);
        let v: Vec<f32> = (0..case.queries * d)
            .map(|_| rng.gen_range(-0.02f32..0.02))
            .collect();
        let t_f = case.queries / CAMERAS.len();
        let stride = (mcfg.action_horizon / t_f).max(1);
        ExtraActionTokens {
            tokens: Tensor::from_vec(v, (1, case.queries, d), &device).unwrap(), // [1, K, d]
            // τ = stride·(j+1) per camera, as action-step index τ − 1
            positions: (0..case.queries)
                .map(|k| Some((stride * (k % t_f + 1) - 1) as f64))
                .collect(),
        }
    });
    let unit = |dim: usize| MinMax {
        min: vec![-1.0; dim],
        max: vec![1.0; dim],
        q01: None,
        q99: None,
    };
    let spec = PolicySpec {
        family: "fastwam".into(),
        video_cameras: CAMERAS.iter().map(|c| c.to_string()).collect(),
        image_size: [case.image, case.image],
        action_key: "action".into(),
        state_key: "observation.state".into(),
        action_stats: unit(mcfg.action_dit_config.action_dim),
        state_stats: unit(mcfg.proprio_dim),
        text: TextSpec::StandIn {
            context_len: if case.image > 64 { 128 } else { 8 },
            dim: mcfg.video_dit_config.text_dim,
        },
        vae: root().join("tests/fixtures/fastwam/vae_encode.safetensors"),
        vae_config: serde_json::to_value(tiny_vae()).expect("vae config"),
        dataset: root().join("tests/fixtures/datasets/mw-v30-image"),
        split: None,
    };
    let vae = robust_wam::policy::load_vae(&spec.vae, &tiny_vae(), &device).expect("tiny VAE");
    let model = Box::new(robust_wam::wam::fastwam::policy::FastWamPolicy::new(
        model, vae,
    ));
    Policy::assemble(
        model,
        extra,
        spec,
        Path::new(case.config),
        &device,
        &PolicyOptions::default(),
    )
    .expect("Policy::assemble")
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn p90(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 * 0.9).ceil() as usize).clamp(1, v.len()) - 1]
}

type Client = WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

fn read_binary(ws: &mut Client) -> Vec<u8> {
    loop {
        match ws.read().expect("websocket read") {
            Message::Binary(b) => return b.to_vec(),
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("expected a binary frame, got {other:?}"),
        }
    }
}

fn bench(case: &Case) {
    let runs: usize = std::env::var("SERVE_BENCH_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(case.default_runs);
    let t0 = Instant::now();
    let direct = build(case);
    let served = build(case);
    let build_s = t0.elapsed().as_secs_f64();
    let (state_dim, horizon, action_dim) =
        (direct.state_dim(), direct.horizon(), direct.action_dim());

    // The observation: LIBERO keys, uint8 HWC images, float64 state (as openpi's LIBERO client).
    let mut rng = StdRng::seed_from_u64(1);
    let s = case.image;
    let pixels: Vec<Vec<u8>> = (0..2)
        .map(|_| (0..s * s * 3).map(|_| rng.gen()).collect())
        .collect();
    let state: Vec<f64> = (0..state_dim).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let prompt = "pick up the red block";
    let arr = |dtype, shape: Vec<usize>, data: Vec<u8>| {
        NdArray::new(dtype, shape, data).unwrap().to_value()
    };
    use robust_wam::serve::DType as D;
    let request = encode(&Value::Map(vec![
        (
            Value::from("observation/image"),
            arr(D::U8, vec![s, s, 3], pixels[0].clone()),
        ),
        (
            Value::from("observation/wrist_image"),
            arr(D::U8, vec![s, s, 3], pixels[1].clone()),
        ),
        (
            Value::from("observation/state"),
            arr(
                D::F64,
                vec![state_dim],
                state.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ),
        ),
        (Value::from("prompt"), Value::from(prompt)),
    ]));
    let input = PolicyInput {
        images: CAMERAS
            .iter()
            .zip(&pixels)
            .map(|(c, p)| {
                (
                    c.to_string(),
                    image::RgbImage::from_raw(s as u32, s as u32, p.clone()).unwrap(),
                )
            })
            .collect::<BTreeMap<_, _>>(),
        state: state.iter().map(|&v| v as f32).collect(),
        prompt: prompt.into(),
        seed: SEED,
    };

    let server = Server::bind("127.0.0.1:0", ServeConfig::default()).expect("bind");
    let url = format!("ws://{}", server.local_addr());
    let stop = server.shutdown_handle();
    let join = thread::spawn(move || {
        server.run(move || {
            let mapping = ObsMapping::libero(served.cameras())?;
            Ok(PolicyServer::new(served, mapping, SEED, "bench".into())?)
        })
    });
    let (mut ws, _) = tungstenite::connect(&url).expect("connect");
    decode_observation(&read_binary(&mut ws)).expect("metadata frame");

    let (mut rt, mut inf, mut srv_inf, mut per_req) = (vec![], vec![], vec![], vec![]);
    let mut inf_th = vec![];
    let mut last = (vec![], vec![]);
    for i in 0..=runs {
        let t = Instant::now();
        ws.send(Message::binary(request.clone())).expect("send");
        let resp = decode_observation(&read_binary(&mut ws)).expect("response");
        let rt_ms = t.elapsed().as_secs_f64() * 1e3;
        let actions = resp["actions"].as_array().expect("actions").to_f32_vec();
        let srv_ms = match &resp["server_timing"] {
            Item::Map(m) => match m.get("infer_ms") {
                Some(Item::Plain(v)) => v.as_f64().unwrap_or(f64::NAN),
                _ => f64::NAN,
            },
            _ => f64::NAN,
        };
        let t = Instant::now();
        let out = direct.infer(&input).expect("Policy::infer");
        let inf_ms = t.elapsed().as_secs_f64() * 1e3;
        // The same call on another thread, as the server's model thread runs it.
        let th_ms = thread::scope(|sc| {
            sc.spawn(|| {
                let t = Instant::now();
                direct.infer(&input).expect("Policy::infer");
                t.elapsed().as_secs_f64() * 1e3
            })
            .join()
            .unwrap()
        });
        if i > 0 {
            rt.push(rt_ms);
            inf.push(inf_ms);
            srv_inf.push(srv_ms);
            per_req.push(rt_ms - srv_ms);
            inf_th.push(th_ms);
        }
        last = (actions, out.actions);
    }
    assert_eq!(last.0.len(), horizon * action_dim);
    assert_eq!(
        last.0, last.1,
        "served and direct actions differ on the same observation"
    );
    ws.close(None).ok();
    while ws.read().is_ok() {}
    stop.shutdown();
    join.join().unwrap().expect("server");

    let (rt_med, rt_p90) = (median(&mut rt.clone()), p90(&mut rt));
    let inf_med = median(&mut inf);
    let srv_med = median(&mut srv_inf);
    let per_req_med = median(&mut per_req);
    let th_med = median(&mut inf_th);
    let overhead = rt_med - inf_med;
    let budget = 5.0f64.max(0.02 * inf_med);
    println!(
        "{:<8} H={horizon}×{action_dim} images 2×{s}² state {state_dim}: build {build_s:.1}s, \
         {runs} requests",
        case.name
    );
    println!(
        "  round trip median {rt_med:.2} ms  p90 {rt_p90:.2} ms | Policy::infer median \
         {inf_med:.2} ms (on a spawned thread {th_med:.2}; server-side infer_ms median \
         {srv_med:.2})"
    );
    println!(
        "  server overhead {overhead:.2} ms ({:.2} %), target ≤ {budget:.2} ms \
         (5 ms or 2 %, whichever is larger): {}",
        100.0 * overhead / inf_med,
        if overhead <= budget { "MET" } else { "NOT MET" }
    );
    println!(
        "  per request (round trip − that request's server-side infer_ms): median \
         {per_req_med:.2} ms: {}",
        if per_req_med <= budget {
            "MET"
        } else {
            "NOT MET"
        }
    );
}

fn main() {
    let only = std::env::var("SERVE_BENCH_CONFIGS").ok();
    println!(
        "serve bench: {} threads, load average {}",
        candle_core::utils::get_num_threads(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    for case in &CASES {
        if only.as_deref().is_some_and(|o| !case.name.starts_with(o)) {
            continue;
        }
        bench(case);
    }
}
