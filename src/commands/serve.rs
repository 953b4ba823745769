//! `robust-wam serve --checkpoint EXPORT_DIR | --config CONFIG.yaml [--host 127.0.0.1]
//! [--port 8000] [--device cpu]`: an openpi websocket policy server (the stock `openpi-client` drives it; docs/serve.md).
//! Binds the port first, then loads the policy on the model thread: clients that connect
//! meanwhile complete the handshake at once and get the metadata frame when the model is ready.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::Args;

use crate::commands::predict::{load_policy, PolicyArgs, PolicySource};
use crate::serve::adapter::PolicyServer;
use crate::serve::server::DEFAULT_MAX_CONNECTIONS;
use crate::serve::{BoxError, ObsMapping, ServeConfig, Server};
use crate::util::parse_device;

/// Arguments of `robust-wam serve`.
#[derive(Debug, Args)]
pub struct ServeArgs {
    /// The policy (an export, or a finetune config's base model) and its sampling flags.
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Address to listen on (`0.0.0.0` to accept other machines).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port to listen on (0: any free port, printed at start).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Observation key of a camera, `CAMERA=KEY` (repeat for every camera of the checkpoint).
    /// Default: openpi's LIBERO keys, the checkpoint's first camera ← `observation/image`, the
    /// second ← `observation/wrist_image`. Nested maps: `images/cam_high`.
    #[arg(long = "image", value_name = "CAMERA=KEY")]
    pub images: Vec<String>,
    /// Observation key(s) concatenated into the proprio state, in order (default
    /// `observation/state`).
    #[arg(long = "state-key", value_name = "KEY")]
    pub state_keys: Vec<String>,
    /// Observation key of the instruction (default `prompt`).
    #[arg(long, value_name = "KEY")]
    pub prompt_key: Option<String>,
    /// Instruction used when a request has no prompt key (default: such a request is refused).
    #[arg(long)]
    pub default_prompt: Option<String>,
    /// A YAML key mapping (`images: {CAMERA: KEY}`, `state: [KEY]`, `prompt: KEY`,
    /// `default_prompt: ...`); flags given as well override it.
    #[arg(long)]
    pub mapping: Option<PathBuf>,
    /// Require `Authorization: Api-Key KEY` from clients (openpi-client's `api_key=`).
    #[arg(long, env = "ROBUST_WAM_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Largest request accepted, in MiB (0: no limit). A larger one is refused (close 1009)
    /// without being read. 8 MiB holds three 1280×720 uint8 cameras.
    #[arg(long, default_value_t = 8)]
    pub max_message_mib: usize,
    /// Most connections at once (handshaking or connected); one more gets HTTP 503.
    #[arg(long, default_value_t = DEFAULT_MAX_CONNECTIONS)]
    pub max_connections: usize,
    /// Seconds a client has to send its whole HTTP request head (a slow-drip head is cut).
    #[arg(long, default_value_t = 5.0)]
    pub handshake_timeout_s: f64,
}

/// The observation mapping from the flags (and the `--mapping` file), for these cameras.
pub fn mapping_from_args(args: &ServeArgs, cameras: &[String]) -> anyhow::Result<ObsMapping> {
    let mut m = match &args.mapping {
        Some(p) => ObsMapping::from_yaml_file(p)?,
        None if args.images.is_empty() => ObsMapping::libero(cameras)?,
        None => ObsMapping {
            images: Default::default(),
            state: vec!["observation/state".into()],
            prompt: "prompt".into(),
            default_prompt: None,
        },
    };
    for spec in &args.images {
        let Some((cam, key)) = spec.split_once('=') else {
            bail!(
                "--image {spec}: expected CAMERA=KEY, e.g. --image {}=observation/image",
                cameras.first().map_or("CAMERA", String::as_str)
            );
        };
        m.images.insert(cam.to_string(), key.to_string());
    }
    if !args.state_keys.is_empty() {
        m.state = args.state_keys.clone();
    }
    if let Some(p) = &args.prompt_key {
        m.prompt = p.clone();
    }
    if args.default_prompt.is_some() {
        m.default_prompt = args.default_prompt.clone();
    }
    m.validate(cameras)?;
    Ok(m)
}

/// Run the command (until Ctrl-C).
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    // located (and a hub id resolved) before binding; the label holds no host path
    let source = args.policy.source()?;
    if let PolicySource::Config(p) = &source {
        p.canonicalize()
            .with_context(|| format!("--config {}", p.display()))?;
    }
    if args.max_connections == 0 {
        bail!("--max-connections 0: give at least 1 (default {DEFAULT_MAX_CONNECTIONS})");
    }
    if !(args.handshake_timeout_s.is_finite() && args.handshake_timeout_s > 0.0) {
        bail!(
            "--handshake-timeout-s {}: give a positive number of seconds (default 5)",
            args.handshake_timeout_s
        );
    }
    let config = ServeConfig {
        max_message_bytes: (args.max_message_mib > 0)
            .then_some(args.max_message_mib.saturating_mul(1 << 20)),
        max_connections: args.max_connections,
        handshake_timeout: Duration::from_secs_f64(args.handshake_timeout_s.min(3600.0)),
        api_key: args.api_key.clone(),
        ..ServeConfig::default()
    };
    // Bind before loading: openpi-client 0.1.2 gives up at once on "connection refused".
    let server = Server::bind((args.host.as_str(), args.port), config)
        .with_context(|| format!("--host {} --port {}", args.host, args.port))?;
    let addr = server.local_addr();
    if !addr.ip().is_loopback() && args.api_key.is_none() {
        eprintln!(
            "[serve] WARNING: listening on {addr} with no API key: anyone who can reach this \
             port can use the policy and hold its connections. Set --api-key (or \
             ROBUST_WAM_API_KEY) or bind --host 127.0.0.1 (docs/serve.md, \"Threat model\")"
        );
    }
    if args.max_message_mib == 0 {
        eprintln!(
            "[serve] WARNING: --max-message-mib 0: no message size limit; one client can make \
             the server hold a message as large as it sends"
        );
    }
    let label = source.label();
    println!("robust-wam serve: ws://{addr} (loading {label})");
    let stop = server.shutdown_handle();
    let pressed = Arc::new(AtomicBool::new(false));
    ctrlc::set_handler(move || {
        if pressed.swap(true, Ordering::SeqCst) {
            eprintln!("[serve] second Ctrl-C: exiting now");
            std::process::exit(130);
        }
        eprintln!("[serve] Ctrl-C: finishing requests in flight, then stopping (again to force)");
        stop.shutdown();
    })
    .context("installing the Ctrl-C handler")?;
    let opts = args.policy.load.options()?;
    let device_name = args.policy.load.device.clone();
    let seed = args.policy.seed;
    server
        .run(move || -> Result<PolicyServer, BoxError> {
            let device = parse_device(&device_name)?;
            let policy = load_policy(&source, &device, &opts)?;
            let mapping = mapping_from_args(&args, policy.cameras())?;
            let served = PolicyServer::new(policy, mapping, seed, label)?;
            let m = served.mapping();
            let p = served.policy();
            println!(
                "policy ready: {} cameras {:?} ← {:?}, state[{}] ← {:?}, prompt ← {:?}; \
                 actions [{}, {}]",
                p.cameras().len(),
                p.cameras(),
                p.cameras().iter().map(|c| &m.images[c]).collect::<Vec<_>>(),
                p.state_dim(),
                m.state,
                m.prompt,
                p.horizon(),
                p.action_dim(),
            );
            Ok(served)
        })
        .context("robust-wam serve")?;
    Ok(())
}
