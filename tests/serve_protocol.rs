//! The server's protocol behaviour, driven by a tungstenite client, against a deterministic test
//! policy (a test double: it echoes an array of the observation back as actions, so every
//! round trip can be checked).
//!
//! Observation keys the test policy reads: `x` (any numeric array; required), `tag` (int, added
//! to every action), `sleep_ms` (int, simulated inference time).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use rmpv::Value;
use robust_wam::serve::codec::{decode_observation, encode};
use robust_wam::serve::{
    BoxError, DType, Item, NdArray, Observation, Response, ServeConfig, ServeError, ServePolicy,
    Server, ShutdownHandle,
};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::{Message, WebSocket};

/// Echoes up to the first 8 values of `x` (+ `tag`) as a [1, k] chunk; counts its calls.
struct Echo {
    calls: Arc<AtomicUsize>,
}

fn int(obs: &Observation, key: &str) -> i64 {
    match obs.get(key) {
        Some(Item::Plain(v)) => v.as_i64().unwrap_or(0),
        _ => 0,
    }
}

impl ServePolicy for Echo {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({"server": "test-echo", "action_horizon": 1, "image_keys": ["x"]})
    }

    fn infer(&self, obs: &Observation) -> Result<Response, BoxError> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        let sleep = int(obs, "sleep_ms");
        if sleep > 0 {
            thread::sleep(Duration::from_millis(sleep as u64));
        }
        let x = obs
            .get("x")
            .and_then(Item::as_array)
            .ok_or("observation has no array `x`; send {\"x\": np.array(...)}")?;
        if int(obs, "panic") == 1 {
            panic!("test policy asked to panic");
        }
        let tag = int(obs, "tag") as f32;
        let actions: Vec<f32> = x
            .to_f32_vec()
            .into_iter()
            .take(8)
            .map(|v| v + tag)
            .collect();
        let k = actions.len();
        Ok(Response {
            actions,
            horizon: 1,
            action_dim: k,
            policy_timing: [("custom_ms".to_string(), 1.5)].into(),
        })
    }
}

struct Running {
    addr: SocketAddr,
    stop: ShutdownHandle,
    join: thread::JoinHandle<Result<(), ServeError>>,
    calls: Arc<AtomicUsize>,
}

impl Running {
    fn url(&self) -> String {
        format!("ws://{}", self.addr)
    }
    fn stop(self) -> Result<(), ServeError> {
        self.stop.shutdown();
        self.join.join().unwrap()
    }
}

fn start_with(config: ServeConfig, load_delay: Duration) -> Running {
    let server = Server::bind("127.0.0.1:0", config).unwrap();
    let addr = server.local_addr();
    let stop = server.shutdown_handle();
    let calls = Arc::new(AtomicUsize::new(0));
    let c = calls.clone();
    let join = thread::spawn(move || {
        server.run(move || {
            thread::sleep(load_delay);
            Ok(Echo { calls: c })
        })
    });
    Running {
        addr,
        stop,
        join,
        calls,
    }
}

fn start() -> Running {
    start_with(ServeConfig::default(), Duration::ZERO)
}

type Client = WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

/// Connect and read the metadata frame (which must be binary and come first).
fn connect(url: &str) -> (Client, Observation) {
    let (mut ws, _) = tungstenite::connect(url).unwrap();
    match ws.read().unwrap() {
        Message::Binary(b) => {
            let meta = decode_observation(&b).unwrap();
            (ws, meta)
        }
        other => panic!("first frame is not binary metadata: {other:?}"),
    }
}

fn array_value(dtype: DType, shape: Vec<usize>, data: Vec<u8>) -> Value {
    NdArray::new(dtype, shape, data).unwrap().to_value()
}

fn request(entries: Vec<(&str, Value)>) -> Message {
    Message::binary(encode(&Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )))
}

fn f32_x(values: &[f32]) -> Value {
    NdArray::from_f32(vec![values.len()], values)
        .unwrap()
        .to_value()
}

/// Read the response frame and return its decoded map.
fn response(ws: &mut Client) -> Observation {
    loop {
        match ws.read().unwrap() {
            Message::Binary(b) => return decode_observation(&b).unwrap(),
            Message::Pong(_) | Message::Ping(_) => continue,
            other => panic!("expected a binary response, got {other:?}"),
        }
    }
}

fn actions(resp: &Observation) -> &NdArray {
    resp["actions"].as_array().expect("actions is an ndarray")
}

/// Expect a text error frame containing `needle`, then a close with code 1011.
fn expect_refusal(ws: &mut Client, needle: &str) {
    match ws.read().unwrap() {
        Message::Text(t) => assert!(t.contains(needle), "error frame {t:?} lacks {needle:?}"),
        other => panic!("expected a text error frame, got {other:?}"),
    }
    match ws.read() {
        Ok(Message::Close(Some(frame))) => assert_eq!(frame.code, CloseCode::Error),
        other => panic!("expected close 1011, got {other:?}"),
    }
}

#[test]
fn metadata_comes_first_as_a_binary_map() {
    let srv = start();
    let (mut ws, meta) = connect(&srv.url());
    assert_eq!(meta["server"].as_str(), Some("test-echo"));
    match &meta["action_horizon"] {
        Item::Plain(v) => assert_eq!(v.as_u64(), Some(1)),
        other => panic!("{other:?}"),
    }
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn every_dtype_round_trips_and_timings_are_floats() {
    let srv = start();
    let (mut ws, _) = connect(&srv.url());
    let values = [0.0f64, 1.0, 2.0, 3.0, 4.0, 5.0];
    for (i, d) in DType::ALL.into_iter().enumerate() {
        let bytes: Vec<u8> = values
            .iter()
            .flat_map(|&v| match d {
                DType::Bool => vec![u8::from(v as i64 % 2 == 1)],
                DType::U8 => vec![v as u8],
                DType::I8 => vec![(v as i8).wrapping_neg() as u8],
                DType::U16 => (v as u16).to_le_bytes().to_vec(),
                DType::I16 => (-(v as i16)).to_le_bytes().to_vec(),
                DType::F16 => half::f16::from_f64(v / 4.0).to_le_bytes().to_vec(),
                DType::U32 => (v as u32 * 1000).to_le_bytes().to_vec(),
                DType::I32 => (-(v as i32) * 1000).to_le_bytes().to_vec(),
                DType::F32 => (v as f32 * 0.5).to_le_bytes().to_vec(),
                DType::U64 => (v as u64).to_le_bytes().to_vec(),
                DType::I64 => (-(v as i64)).to_le_bytes().to_vec(),
                DType::F64 => (v * 0.1).to_le_bytes().to_vec(),
            })
            .collect();
        let want: Vec<f32> = values
            .iter()
            .map(|&v| match d {
                DType::Bool => (v as i64 % 2) as f32,
                DType::U8 | DType::U64 => v as f32,
                DType::I8 | DType::I16 | DType::I64 => -v as f32,
                DType::U16 => v as f32,
                DType::F16 => (v / 4.0) as f32,
                DType::U32 => v as f32 * 1000.0,
                DType::I32 => -v as f32 * 1000.0,
                DType::F32 => v as f32 * 0.5,
                DType::F64 => (v * 0.1) as f32,
            })
            .collect();
        ws.send(request(vec![("x", array_value(d, vec![2, 3], bytes))]))
            .unwrap();
        let resp = response(&mut ws);
        let a = actions(&resp);
        assert_eq!(a.dtype(), DType::F32, "{d}");
        assert_eq!(a.shape(), &[1, 6], "{d}");
        assert_eq!(a.to_f32_vec(), want, "{d}");
        let Item::Map(server) = &resp["server_timing"] else {
            panic!("server_timing is not a map")
        };
        for key in ["infer_ms", "queue_ms", "decode_ms"] {
            assert!(
                matches!(&server[key], Item::Plain(Value::F64(v)) if *v >= 0.0),
                "{key}"
            );
        }
        assert_eq!(server.contains_key("prev_total_ms"), i > 0);
        let Item::Map(policy) = &resp["policy_timing"] else {
            panic!("policy_timing is not a map")
        };
        assert!(matches!(&policy["custom_ms"], Item::Plain(Value::F64(v)) if *v == 1.5));
        assert!(matches!(&policy["infer_ms"], Item::Plain(Value::F64(_))));
    }
    // A numpy-style big-endian float32 array is byte-swapped.
    let be: Vec<u8> = [1.5f32, -2.0]
        .iter()
        .flat_map(|v| v.to_be_bytes())
        .collect();
    let mut m = array_value(DType::F32, vec![2], vec![0; 8]);
    if let Value::Map(entries) = &mut m {
        for (k, v) in entries.iter_mut() {
            match k.as_slice() {
                Some(b"dtype") => *v = Value::from(">f4"),
                Some(b"data") => *v = Value::Binary(be.clone()),
                _ => {}
            }
        }
    }
    ws.send(request(vec![("x", m)])).unwrap();
    assert_eq!(actions(&response(&mut ws)).to_f32_vec(), vec![1.5, -2.0]);
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn bad_requests_get_a_text_frame_and_close_1011_and_the_server_keeps_serving() {
    let srv = start();
    let cases: Vec<(Message, &str)> = vec![
        (request(vec![("y", Value::from(1))]), "no array `x`"),
        (Message::binary(vec![0x81u8]), "not valid MessagePack"),
        (
            Message::binary(encode(&Value::Array(vec![]))),
            "expected a map",
        ),
        (
            request(vec![(
                "x",
                Value::Map(vec![
                    (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
                    (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 5])),
                    (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
                    (
                        Value::Binary(b"shape".to_vec()),
                        Value::Array(vec![Value::from(2)]),
                    ),
                ]),
            )]),
            "array `x`: `data` holds 5 bytes but shape [2] of dtype <f4 needs 8",
        ),
        (
            request(vec![("x", f32_x(&[1.0])), ("panic", Value::from(1))]),
            "the policy panicked: test policy asked to panic",
        ),
    ];
    for (msg, needle) in cases {
        let (mut ws, _) = connect(&srv.url());
        ws.send(msg).unwrap();
        expect_refusal(&mut ws, needle);
    }
    // A text frame is an openpi protocol violation: the reason, then 1008 (policy violation).
    let (mut ws, _) = connect(&srv.url());
    ws.send(Message::text("hello")).unwrap();
    match ws.read().unwrap() {
        Message::Text(t) => assert!(t.contains("text frame"), "{t}"),
        other => panic!("expected a text error frame, got {other:?}"),
    }
    match ws.read() {
        Ok(Message::Close(Some(frame))) => assert_eq!(frame.code, CloseCode::Policy),
        other => panic!("expected close 1008, got {other:?}"),
    }
    // The server still answers, including after its policy panicked.
    let (mut ws, _) = connect(&srv.url());
    ws.send(request(vec![("x", f32_x(&[4.0]))])).unwrap();
    assert_eq!(actions(&response(&mut ws)).to_f32_vec(), vec![4.0]);
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn a_connection_serves_many_requests_until_the_client_closes() {
    let srv = start();
    let (mut ws, _) = connect(&srv.url());
    for i in 0..50 {
        ws.send(request(vec![
            ("x", f32_x(&[i as f32, 1.0])),
            ("tag", Value::from(i)),
        ]))
        .unwrap();
        assert_eq!(
            actions(&response(&mut ws)).to_f32_vec(),
            vec![2.0 * i as f32, 1.0 + i as f32]
        );
    }
    ws.close(None).unwrap();
    // The close handshake completes: the server answers our close.
    loop {
        match ws.read() {
            Ok(Message::Close(_)) | Err(tungstenite::Error::ConnectionClosed) => break,
            Ok(_) => continue,
            Err(e) => panic!("close handshake failed: {e}"),
        }
    }
    assert_eq!(srv.calls.load(Ordering::SeqCst), 50);
    srv.stop().unwrap();
}

fn http_get(addr: SocketAddr, path: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[test]
fn healthz_answers_ok_other_paths_426_and_probes_are_harmless() {
    let srv = start();
    let ok = http_get(srv.addr, "/healthz");
    assert!(ok.starts_with("HTTP/1.1 200 OK\r\n"), "{ok}");
    assert!(ok.ends_with("\r\n\r\nOK\n"), "{ok}");
    let other = http_get(srv.addr, "/");
    assert!(other.starts_with("HTTP/1.1 426 "), "{other}");
    // A port probe: open and close without a request.
    drop(TcpStream::connect(srv.addr).unwrap());
    // WebSocket on any path works.
    let (mut ws, meta) = connect(&format!("{}/some/path", srv.url()));
    assert_eq!(meta["server"].as_str(), Some("test-echo"));
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn concurrent_connections_are_all_served_without_mixing_answers() {
    let srv = start();
    let url = srv.url();
    let t = Instant::now();
    let clients: Vec<_> = (0..3)
        .map(|c| {
            let url = url.clone();
            thread::spawn(move || {
                let (mut ws, _) = connect(&url);
                for i in 0..5 {
                    let tag = 100 * c + i;
                    ws.send(request(vec![
                        ("x", f32_x(&[0.0, 0.5])),
                        ("tag", Value::from(tag)),
                        ("sleep_ms", Value::from(20)),
                    ]))
                    .unwrap();
                    let got = actions(&response(&mut ws)).to_f32_vec();
                    assert_eq!(
                        got,
                        vec![tag as f32, tag as f32 + 0.5],
                        "client {c} req {i}"
                    );
                }
                ws.close(None).unwrap();
            })
        })
        .collect();
    for c in clients {
        c.join().unwrap();
    }
    // 15 requests of 20 ms each, served one at a time by the single model thread.
    assert!(
        t.elapsed() >= Duration::from_millis(300),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(srv.calls.load(Ordering::SeqCst), 15);
    srv.stop().unwrap();
}

#[test]
fn pings_are_answered_while_inference_runs() {
    let srv = start();
    let (mut ws, _) = connect(&srv.url());
    ws.send(request(vec![
        ("x", f32_x(&[3.0])),
        ("sleep_ms", Value::from(800)),
    ]))
    .unwrap();
    let t = Instant::now();
    ws.send(Message::Ping(b"keepalive".to_vec().into()))
        .unwrap();
    match ws.read().unwrap() {
        Message::Pong(p) => assert_eq!(&p[..], b"keepalive"),
        other => panic!("expected the Pong before the answer, got {other:?}"),
    }
    let pong_after = t.elapsed();
    assert!(
        pong_after < Duration::from_millis(600),
        "pong after {pong_after:?}"
    );
    assert_eq!(actions(&response(&mut ws)).to_f32_vec(), vec![3.0]);
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn a_client_that_leaves_mid_request_does_not_disturb_others() {
    let srv = start();
    {
        let (mut ws, _) = connect(&srv.url());
        ws.send(request(vec![
            ("x", f32_x(&[1.0])),
            ("sleep_ms", Value::from(300)),
        ]))
        .unwrap();
        // Queue a second client's request behind it, then drop the first socket mid-request.
        drop(ws);
    }
    let (mut ws, _) = connect(&srv.url());
    ws.send(request(vec![("x", f32_x(&[9.0]))])).unwrap();
    assert_eq!(actions(&response(&mut ws)).to_f32_vec(), vec![9.0]);
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn large_messages_over_tungstenite_default_frame_limit_are_accepted() {
    // Over the default limit (8 MiB) too: --max-message-mib 32.
    let config = ServeConfig {
        max_message_bytes: Some(32 << 20),
        ..ServeConfig::default()
    };
    let srv = start_with(config, Duration::ZERO);
    let (mut ws, _) = connect(&srv.url());
    let n = 20 << 20; // 20 MiB of uint8, over tungstenite's 16 MiB frame default
    let data: Vec<u8> = (0..n).map(|i| (i % 251) as u8).collect();
    ws.send(request(vec![("x", array_value(DType::U8, vec![n], data))]))
        .unwrap();
    let got = actions(&response(&mut ws)).to_f32_vec();
    assert_eq!(got, (0..8).map(|i| i as f32).collect::<Vec<_>>());
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn metadata_waits_for_the_policy_while_the_handshake_completes_at_once() {
    let srv = start_with(ServeConfig::default(), Duration::from_millis(700));
    let t = Instant::now();
    let (mut ws, _) = tungstenite::connect(srv.url()).unwrap();
    assert!(
        t.elapsed() < Duration::from_millis(500),
        "handshake took {:?}",
        t.elapsed()
    );
    // A Ping during loading is answered.
    ws.send(Message::Ping(b"p".to_vec().into())).unwrap();
    let mut got_pong = false;
    let meta = loop {
        match ws.read().unwrap() {
            Message::Pong(_) => got_pong = true,
            Message::Binary(b) => break decode_observation(&b).unwrap(),
            other => panic!("unexpected {other:?}"),
        }
    };
    assert!(got_pong, "the Ping sent during loading was not answered");
    assert!(
        t.elapsed() >= Duration::from_millis(600),
        "{:?}",
        t.elapsed()
    );
    assert_eq!(meta["server"].as_str(), Some("test-echo"));
    ws.close(None).unwrap();
    srv.stop().unwrap();
}

#[test]
fn a_policy_that_fails_to_load_is_reported_to_the_client_and_by_run() {
    let server = Server::bind("127.0.0.1:0", ServeConfig::default()).unwrap();
    let url = format!("ws://{}", server.local_addr());
    let join = thread::spawn(move || {
        server.run(|| -> Result<Echo, BoxError> {
            thread::sleep(Duration::from_millis(300));
            Err("checkpoint /nope has no config.json".into())
        })
    });
    let (mut ws, _) = tungstenite::connect(&url).unwrap();
    expect_refusal(
        &mut ws,
        "could not load its policy: checkpoint /nope has no config.json",
    );
    let err = join.join().unwrap().unwrap_err();
    assert!(
        matches!(err, ServeError::Load(ref m) if m.contains("/nope")),
        "{err}"
    );
}

#[test]
fn shutdown_closes_idle_connections_with_1001_and_run_returns() {
    let srv = start();
    let (mut ws, _) = connect(&srv.url());
    srv.stop.shutdown();
    match ws.read() {
        Ok(Message::Close(Some(f))) => assert_eq!(f.code, CloseCode::Away),
        other => panic!("expected close 1001, got {other:?}"),
    }
    srv.join.join().unwrap().unwrap();
}

#[test]
fn an_api_key_when_configured_is_required() {
    let config = ServeConfig {
        api_key: Some("s3cret".into()),
        ..ServeConfig::default()
    };
    let srv = start_with(config, Duration::ZERO);
    match tungstenite::connect(srv.url()) {
        Err(tungstenite::Error::Http(resp)) => assert_eq!(resp.status(), 401),
        other => panic!("expected 401, got {:?}", other.map(|_| ())),
    }
    let mut req = tungstenite::client::IntoClientRequest::into_client_request(srv.url()).unwrap();
    req.headers_mut()
        .insert("Authorization", "Api-Key s3cret".parse().unwrap());
    let (mut ws, _) = tungstenite::connect(req).unwrap();
    assert!(matches!(ws.read().unwrap(), Message::Binary(_)));
    ws.close(None).unwrap();
    srv.stop().unwrap();
}
