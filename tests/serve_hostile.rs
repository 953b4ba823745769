//! `robust-wam serve` against hostile and broken clients (issue 11, probe 6): every attack the
//! probes found, each followed by a healthy client that must still be served.
//!
//! Tests that measure the server process (peak RSS, threads, CPU, the fd limit) run it in a
//! child process: this test binary re-executed to run only [`hostile_child_server`], which
//! serves a test policy with the limits given in `SERVE_HOSTILE_CHILD`. Its `/proc/<pid>`
//! then describes the server alone. The other tests run the server in-process.

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rmpv::Value;
use robust_wam::serve::codec::{
    check_structure, decode_observation, decode_observation_with, encode, DecodeLimits,
};
use robust_wam::serve::{
    BoxError, CodecError, DType, Item, NdArray, Observation, Response, ServeConfig, ServeError,
    ServePolicy, Server, ShutdownHandle,
};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::Message;

// ---------------------------------------------------------------------------------------------
// The test policy and an in-process server.

/// Echoes the values of the array `x` as a [1, k] chunk (NaN and inf included, unchecked).
struct Echo;

impl ServePolicy for Echo {
    fn metadata(&self) -> serde_json::Value {
        serde_json::json!({"server": "test-echo"})
    }

    fn infer(&self, obs: &Observation) -> Result<Response, BoxError> {
        let x = obs
            .get("x")
            .and_then(Item::as_array)
            .ok_or("observation has no array `x`")?;
        let actions: Vec<f32> = x.to_f32_vec().into_iter().take(8).collect();
        Ok(Response {
            action_dim: actions.len(),
            actions,
            horizon: 1,
            policy_timing: Default::default(),
        })
    }
}

struct Running {
    addr: SocketAddr,
    stop: ShutdownHandle,
    join: thread::JoinHandle<Result<(), ServeError>>,
}

impl Running {
    fn start(config: ServeConfig) -> Running {
        let server = Server::bind("127.0.0.1:0", config).unwrap();
        let addr = server.local_addr();
        let stop = server.shutdown_handle();
        let join = thread::spawn(move || server.run(|| Ok(Echo)));
        Running { addr, stop, join }
    }

    fn stop(self) {
        self.stop.shutdown();
        self.join.join().unwrap().unwrap();
    }
}

fn quiet(config: ServeConfig) -> ServeConfig {
    ServeConfig {
        log: false,
        ..config
    }
}

type Client = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

fn connect(addr: SocketAddr) -> Client {
    let (mut ws, _) = tungstenite::connect(format!("ws://{addr}")).unwrap();
    ws.get_ref_stream()
        .set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    match ws.read().unwrap() {
        Message::Binary(_) => ws,
        other => panic!("first frame is not the metadata: {other:?}"),
    }
}

trait StreamRef {
    fn get_ref_stream(&self) -> &TcpStream;
}

impl StreamRef for Client {
    fn get_ref_stream(&self) -> &TcpStream {
        match self.get_ref() {
            tungstenite::stream::MaybeTlsStream::Plain(s) => s,
            _ => unreachable!("plain ws://"),
        }
    }
}

fn f32_request(values: &[f32]) -> Message {
    let x = NdArray::from_f32(vec![values.len()], values).unwrap();
    Message::binary(encode(&Value::Map(vec![(Value::from("x"), x.to_value())])))
}

/// A healthy client: connect, one request, the echoed actions back, close.
fn healthy(addr: SocketAddr) {
    let mut ws = connect(addr);
    ws.send(f32_request(&[1.5, -2.0])).unwrap();
    loop {
        match ws.read().unwrap() {
            Message::Binary(b) => {
                let resp = decode_observation(&b).unwrap();
                let a = resp["actions"].as_array().unwrap();
                assert_eq!(a.to_f32_vec(), vec![1.5, -2.0]);
                break;
            }
            Message::Ping(_) | Message::Pong(_) => continue,
            other => panic!("expected the answer, got {other:?}"),
        }
    }
    let _ = ws.close(None);
}

/// Read the text error frame and then the close frame; returns (text, close code, reason).
fn refusal(ws: &mut Client) -> (String, CloseCode, String) {
    let text = match ws.read().unwrap() {
        Message::Text(t) => t.to_string(),
        other => panic!("expected a text error frame, got {other:?}"),
    };
    match ws.read() {
        Ok(Message::Close(Some(f))) => (text, f.code, f.reason.to_string()),
        other => panic!("expected a close frame after {text:?}, got {other:?}"),
    }
}

fn raw_request(addr: SocketAddr, head: &str) -> String {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    s.write_all(head.as_bytes()).unwrap();
    let mut out = String::new();
    let _ = s.read_to_string(&mut out);
    out
}

// ---------------------------------------------------------------------------------------------
// The child server process.

/// The server process of the tests below; does nothing unless run by them (it is `#[ignore]`d
/// and returns at once without `SERVE_HOSTILE_CHILD`). Prints `LISTEN <addr>`, serves [`Echo`]
/// until its stdin closes. `SERVE_HOSTILE_CHILD` = `max_message_mib,max_connections,handshake_ms`.
#[test]
#[ignore = "the server process of the other tests of this file, started by them"]
fn hostile_child_server() {
    let Ok(spec) = std::env::var("SERVE_HOSTILE_CHILD") else {
        return;
    };
    let v: Vec<u64> = spec.split(',').map(|x| x.parse().unwrap()).collect();
    let config = ServeConfig {
        max_message_bytes: Some((v[0] as usize) << 20),
        max_connections: v[1] as usize,
        handshake_timeout: Duration::from_millis(v[2]),
        ..ServeConfig::default()
    };
    let server = Server::bind("127.0.0.1:0", config).unwrap();
    println!("LISTEN {}", server.local_addr());
    std::io::stdout().flush().unwrap();
    let stop = server.shutdown_handle();
    thread::spawn(move || {
        let mut b = [0u8; 1];
        let _ = std::io::stdin().read(&mut b);
        stop.shutdown();
    });
    server.run(|| Ok(Echo)).unwrap();
}

struct ChildServer {
    child: Child,
    addr: SocketAddr,
    stderr: Arc<Mutex<String>>,
}

impl ChildServer {
    /// Start the child server; `nofile`: an fd limit for it (`ulimit -n`).
    fn start(
        max_message_mib: u64,
        max_connections: u64,
        handshake_ms: u64,
        nofile: Option<u32>,
    ) -> Self {
        let exe = std::env::current_exe().unwrap();
        let args = [
            "hostile_child_server",
            "--exact",
            "--ignored",
            "--nocapture",
            "--test-threads=1",
        ];
        let mut cmd = match nofile {
            Some(n) => {
                let mut c = Command::new("sh");
                c.arg("-c")
                    .arg(format!("ulimit -n {n} && exec \"$0\" \"$@\""))
                    .arg(&exe)
                    .args(args);
                c
            }
            None => {
                let mut c = Command::new(&exe);
                c.args(args);
                c
            }
        };
        let mut child = cmd
            .env(
                "SERVE_HOSTILE_CHILD",
                format!("{max_message_mib},{max_connections},{handshake_ms}"),
            )
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = Arc::new(Mutex::new(String::new()));
        {
            let stderr = stderr.clone();
            let mut err = child.stderr.take().unwrap();
            thread::spawn(move || {
                let mut buf = [0u8; 4096];
                while let Ok(n) = err.read(&mut buf) {
                    if n == 0 {
                        break;
                    }
                    stderr
                        .lock()
                        .unwrap()
                        .push_str(&String::from_utf8_lossy(&buf[..n]));
                }
            });
        }
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        let addr = loop {
            line.clear();
            assert!(
                out.read_line(&mut line).unwrap() > 0,
                "child exited: {}",
                stderr.lock().unwrap()
            );
            // libtest may print `test hostile_child_server ... ` in front of it
            if let Some(i) = line.find("LISTEN ") {
                break line[i + "LISTEN ".len()..].trim().parse().unwrap();
            }
        };
        // Keep draining its stdout (libtest's lines) so it never blocks on a full pipe.
        thread::spawn(move || {
            let mut sink = Vec::new();
            let _ = out.read_to_end(&mut sink);
        });
        let s = ChildServer {
            child,
            addr,
            stderr,
        };
        s.wait_ready();
        s
    }

    fn wait_ready(&self) {
        let t = Instant::now();
        while !self.log().contains("policy ready") {
            assert!(t.elapsed() < Duration::from_secs(10), "{}", self.log());
            thread::sleep(Duration::from_millis(10));
        }
    }

    fn pid(&self) -> u32 {
        self.child.id()
    }

    /// A field of /proc/<pid>/status in kB (VmHWM, VmRSS) or as a count (Threads).
    fn status(&self, field: &str) -> u64 {
        let text = std::fs::read_to_string(format!("/proc/{}/status", self.pid())).unwrap();
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{field}:")))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {field} in /proc/{}/status", self.pid()))
    }

    /// utime + stime of the process, in clock ticks.
    fn cpu_ticks(&self) -> u64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.pid())).unwrap();
        // Fields after the `(comm)`: state is field 3; utime, stime are fields 14, 15.
        let rest = &stat[stat.rfind(')').unwrap() + 2..];
        let f: Vec<&str> = rest.split_whitespace().collect();
        f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
    }

    fn log(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }

    /// Whether the server's stderr shows `needle` within `timeout` (its lines reach the test
    /// through a reader thread, so a line the server wrote just before replying may lag).
    fn log_shows(&self, needle: &str, timeout: Duration) -> bool {
        let t = Instant::now();
        loop {
            if self.log().contains(needle) {
                return true;
            }
            if t.elapsed() >= timeout {
                return false;
            }
            thread::sleep(Duration::from_millis(20));
        }
    }

    fn stop(mut self) {
        drop(self.child.stdin.take());
        let t = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                assert!(st.success(), "child server failed: {}", self.log());
                return;
            }
            if t.elapsed() > Duration::from_secs(10) {
                let _ = self.child.kill();
                panic!("child server did not stop: {}", self.log());
            }
            thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for ChildServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

const MIB: u64 = 1 << 20;

/// `{"x": [nil × n]}` with an array32 header.
fn nil_bomb(n: usize) -> Vec<u8> {
    let mut b = vec![0x81, 0xa1, b'x', 0xdd];
    b.extend_from_slice(&(n as u32).to_be_bytes());
    b.resize(b.len() + n, 0xc0);
    b
}

/// Send `frame` on a fresh connection to the child and return the peak-RSS growth in MiB.
fn peak_rss_growth(srv: &ChildServer, frame: Vec<u8>) -> (f64, (String, CloseCode, String)) {
    let mut ws = connect(srv.addr);
    let before = srv.status("VmHWM");
    ws.send(Message::binary(frame)).unwrap();
    let got = refusal_or_answer(&mut ws);
    // The refusal is sent after decoding stopped: the peak has been reached.
    let after = srv.status("VmHWM");
    ((after.saturating_sub(before)) as f64 / 1024.0, got)
}

fn refusal_or_answer(ws: &mut Client) -> (String, CloseCode, String) {
    match ws.read().unwrap() {
        Message::Binary(_) => ("answered".into(), CloseCode::Normal, String::new()),
        Message::Text(t) => match ws.read() {
            Ok(Message::Close(Some(f))) => (t.to_string(), f.code, f.reason.to_string()),
            other => panic!("expected a close after {t:?}, got {other:?}"),
        },
        other => panic!("unexpected {other:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// The attacks.

/// Probe: a 64 MiB frame of nils reached 6.8 GiB RSS (≈ 100× amplification). Now it is refused
/// after 65 536 values, and the server's peak RSS grows by about the frame itself.
#[test]
fn a_nil_bomb_is_refused_quickly_with_bounded_memory() {
    let srv = ChildServer::start(64, 64, 5000, None);
    let frame = nil_bomb((64 * MIB) as usize - 16);
    let t = Instant::now();
    let (growth, (text, code, _)) = peak_rss_growth(&srv, frame);
    let took = t.elapsed();
    eprintln!("nil bomb 64 MiB: refused in {took:?}, peak RSS +{growth:.1} MiB");
    assert!(text.contains("more than 65536 msgpack values"), "{text}");
    assert_eq!(code, CloseCode::Policy);
    assert!(took < Duration::from_secs(20), "{took:?}");
    // The frame is held ~2× while tungstenite assembles it; nothing is built from it.
    assert!(
        growth < 3.0 * 64.0 + 32.0,
        "peak RSS grew by {growth:.1} MiB"
    );
    healthy(srv.addr);
    srv.stop();
}

/// The worst frames the default budget accepts (8 MiB limit): many cheap values, long payloads
/// and long keys. Prints the peak-RSS growth per MiB of frame (docs/serve.md quotes it).
#[test]
fn the_worst_accepted_frames_stay_within_a_few_times_their_size() {
    let srv = ChildServer::start(8, 64, 5000, None);
    let limit = (8 * MIB) as usize;
    // 65 535 one-char strs in a list, then the rest of the frame in one bin.
    let many_strs = {
        let n = 65_530;
        let mut b = vec![0x82, 0xa1, b'x', 0xdd];
        b.extend_from_slice(&(n as u32).to_be_bytes());
        for _ in 0..n {
            b.extend_from_slice(&[0xa1, b'a']);
        }
        b.extend_from_slice(&[0xa1, b'y', 0xc6]);
        let rest = limit - b.len() - 4 - 64;
        b.extend_from_slice(&(rest as u32).to_be_bytes());
        b.resize(b.len() + rest, 7);
        b
    };
    // 32 765 distinct map keys with nil values (each key becomes a String in a BTreeMap).
    let many_keys = {
        let n = 32_760u32;
        let mut b = vec![0x82, 0xa1, b'x', 0xdf];
        b.extend_from_slice(&n.to_be_bytes());
        for i in 0..n {
            b.push(0xa4);
            b.extend_from_slice(&i.to_be_bytes());
            b.push(0xc0);
        }
        b.extend_from_slice(&[0xa1, b'y', 0xc6]);
        let rest = limit - b.len() - 4 - 64;
        b.extend_from_slice(&(rest as u32).to_be_bytes());
        b.resize(b.len() + rest, 7);
        b
    };
    // One key of almost 8 MiB.
    let long_key = {
        let mut b = vec![0x81, 0xdb];
        let n = limit - 64;
        b.extend_from_slice(&(n as u32).to_be_bytes());
        b.resize(b.len() + n, b'k');
        b.push(0xc0);
        b
    };
    let mut worst = 0f64;
    for (name, frame) in [
        ("many strs", many_strs),
        ("many keys", many_keys),
        ("long key", long_key),
    ] {
        let mib = frame.len() as f64 / MIB as f64;
        let (growth, (text, _, _)) = peak_rss_growth(&srv, frame);
        eprintln!(
            "worst frame {name}: {mib:.2} MiB → peak RSS +{growth:.1} MiB ({:.2} MiB per MiB); {}",
            growth / mib,
            &text[..text.len().min(80)]
        );
        worst = worst.max(growth / mib);
    }
    assert!(worst < 6.0, "{worst:.2} MiB of RSS per MiB of frame");
    healthy(srv.addr);
    srv.stop();
}

/// Probe: thread-per-connection with no cap. Now the connection after the cap gets HTTP 503
/// with the reason, and a freed slot is usable again.
#[test]
fn connections_over_the_cap_get_503_with_a_reason() {
    let srv = Running::start(quiet(ServeConfig {
        max_connections: 3,
        ..ServeConfig::default()
    }));
    let mut held: Vec<Client> = (0..3).map(|_| connect(srv.addr)).collect();
    for _ in 0..3 {
        match tungstenite::connect(format!("ws://{}", srv.addr)) {
            Err(tungstenite::Error::Http(resp)) => {
                assert_eq!(resp.status(), 503);
                let body =
                    String::from_utf8_lossy(resp.body().as_deref().unwrap_or(&[])).to_string();
                assert!(body.contains("connection limit (3 connections"), "{body}");
            }
            other => panic!("expected HTTP 503, got {:?}", other.map(|_| ())),
        }
    }
    let _ = held.pop().unwrap().close(None);
    // The slot frees when that connection's thread ends.
    let t = Instant::now();
    loop {
        match tungstenite::connect(format!("ws://{}", srv.addr)) {
            Ok((ws, _)) => {
                drop(ws);
                break;
            }
            Err(_) if t.elapsed() < Duration::from_secs(5) => {
                thread::sleep(Duration::from_millis(50))
            }
            Err(e) => panic!("the freed slot was not reusable: {e}"),
        }
    }
    drop(held);
    thread::sleep(Duration::from_millis(300));
    healthy(srv.addr);
    srv.stop();
}

/// Probe: 300 drip-fed partial heads held 300 threads (the timeout was per read). Now each is
/// cut at the total deadline with 408, and the threads are gone afterwards.
#[test]
fn drip_fed_heads_are_cut_at_the_total_deadline() {
    let srv = ChildServer::start(8, 64, 1000, None);
    let threads_before = srv.status("Threads");
    let head = b"GET / HTTP/1.1\r\nHost: localhost\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nX-Pad: aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa\r\n\r\n";
    let t0 = Instant::now();
    let drippers: Vec<_> = (0..40)
        .map(|_| {
            let addr = srv.addr;
            thread::spawn(move || {
                let mut s = TcpStream::connect(addr).unwrap();
                s.set_read_timeout(Some(Duration::from_millis(100)))
                    .unwrap();
                let start = Instant::now();
                let mut got = Vec::new();
                for &b in head.iter() {
                    if s.write_all(&[b]).is_err() {
                        break;
                    }
                    let mut buf = [0u8; 512];
                    match s.read(&mut buf) {
                        Ok(0) => break,
                        Ok(n) => got.extend_from_slice(&buf[..n]),
                        Err(_) => {} // timeout: keep dripping (10 bytes/s, 15 s for the head)
                    }
                    if !got.is_empty() {
                        let _ = s.set_read_timeout(Some(Duration::from_secs(1)));
                        let mut rest = Vec::new();
                        let _ = s.read_to_end(&mut rest);
                        got.extend(rest);
                        break;
                    }
                }
                (start.elapsed(), String::from_utf8_lossy(&got).to_string())
            })
        })
        .collect();
    thread::sleep(Duration::from_millis(300));
    let threads_during = srv.status("Threads");
    for d in drippers {
        let (took, reply) = d.join().unwrap();
        assert!(
            took >= Duration::from_millis(900) && took < Duration::from_secs(4),
            "a dripped head was cut after {took:?}"
        );
        assert!(reply.starts_with("HTTP/1.1 408 "), "{reply:?}");
    }
    assert!(t0.elapsed() < Duration::from_secs(6), "{:?}", t0.elapsed());
    assert!(
        threads_during >= threads_before + 30,
        "{threads_before} → {threads_during}"
    );
    thread::sleep(Duration::from_millis(200));
    let threads_after = srv.status("Threads");
    assert!(
        threads_after <= threads_before + 1,
        "{threads_before} → {threads_after} threads"
    );
    healthy(srv.addr);
    srv.stop();
}

/// Probe: at the fd limit the accept loop spun at 100 % of a core and `/healthz` timed out.
/// Now it backs off (one log line per burst) and `/healthz` works once fds are free.
#[test]
fn the_accept_loop_backs_off_at_the_fd_limit_and_recovers() {
    let srv = ChildServer::start(8, 1000, 30_000, Some(40));
    // Idle TCP connections (no request: each holds a server fd for the 30 s head deadline).
    let held: Vec<TcpStream> = (0..60)
        .map(|_| TcpStream::connect(srv.addr).unwrap())
        .collect();
    let t = Instant::now();
    while !srv.log().contains("accepting a connection failed") {
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "no EMFILE: {}",
            srv.log()
        );
        thread::sleep(Duration::from_millis(20));
    }
    thread::sleep(Duration::from_millis(200));
    let ticks = srv.cpu_ticks();
    thread::sleep(Duration::from_secs(1));
    let used = srv.cpu_ticks() - ticks; // clock ticks, 100 per second of one core
    assert!(
        used < 30,
        "the accept loop used {used} ticks of CPU in 1 s at the fd limit"
    );
    assert_eq!(
        srv.log().matches("accepting a connection failed").count(),
        1,
        "{}",
        srv.log()
    );
    drop(held);
    let t = Instant::now();
    let mut s = TcpStream::connect(srv.addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .unwrap();
    let mut reply = String::new();
    let _ = s.read_to_string(&mut reply);
    assert!(
        reply.starts_with("HTTP/1.1 200 OK"),
        "{reply:?} {}",
        srv.log()
    );
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    assert!(
        srv.log_shows("accepting again after", Duration::from_secs(2)),
        "{}",
        srv.log()
    );
    healthy(srv.addr);
    eprintln!("at the fd limit: {used} CPU ticks in 1 s");
    srv.stop();
}

/// Probe: an Upgrade without Sec-WebSocket-Key got no HTTP answer. Now every malformed upgrade
/// gets 400 with the reason.
#[test]
fn malformed_upgrades_get_400_with_the_reason() {
    let srv = Running::start(quiet(ServeConfig::default()));
    let key = "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    let cases = [
        ("GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\r\n".to_string(), "no Sec-WebSocket-Key"),
        (format!("GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 8\r\n{key}\r\n"), "Sec-WebSocket-Version \"8\""),
        (format!("GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n{key}\r\n"), "no Sec-WebSocket-Version"),
        (format!("GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nSec-WebSocket-Version: 13\r\n{key}\r\n"), "no `Connection: Upgrade`"),
        (format!("POST / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n{key}\r\n"), "must be a GET"),
        ("GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: short\r\n\r\n".to_string(), "not 16 base64-encoded bytes"),
    ];
    for (head, needle) in cases {
        let reply = raw_request(srv.addr, &head);
        assert!(
            reply.starts_with("HTTP/1.1 400 Bad Request\r\n"),
            "{head:?} → {reply:?}"
        );
        assert!(reply.contains(needle), "{head:?} → {reply:?}");
        assert!(reply.contains("Sec-WebSocket-Version: 13\r\n"), "{reply:?}");
    }
    healthy(srv.addr);
    srv.stop();
}

/// Probe: an oversize frame was dropped without a close reason. Now: a text frame with the
/// explanation, then close 1009 with a reason; nothing of the message is read.
#[test]
fn an_oversize_message_gets_close_1009_with_a_reason() {
    let srv = Running::start(quiet(ServeConfig {
        max_message_bytes: Some(1 << 20),
        ..ServeConfig::default()
    }));
    let mut ws = connect(srv.addr);
    let _ = ws.send(Message::binary(vec![0u8; 3 << 20]));
    let (text, code, reason) = refusal(&mut ws);
    assert!(
        text.contains("over this server's limit of 1048576 bytes"),
        "{text}"
    );
    assert!(text.contains("--max-message-mib"), "{text}");
    assert_eq!(code, CloseCode::Size);
    assert!(
        reason.contains("message too big: 3145728 > 1048576 bytes"),
        "{reason}"
    );
    healthy(srv.addr);
    srv.stop();
}

/// WebSocket protocol violations get close 1002 with the reason; openpi protocol violations (a
/// text frame, a second request in flight, an observation over the decode budget) get 1008.
#[test]
fn protocol_violations_get_1002_or_1008_with_a_reason() {
    let srv = Running::start(quiet(ServeConfig::default()));
    // An unmasked client frame (RFC 6455 §5.1: the server must close).
    let mut ws = connect(srv.addr);
    {
        let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() else {
            unreachable!()
        };
        s.write_all(&[0x82, 0x02, 0x80, 0x80]).unwrap();
    }
    match ws.read() {
        Ok(Message::Close(Some(f))) => {
            assert_eq!(f.code, CloseCode::Protocol);
            assert!(f.reason.contains("protocol error"), "{}", f.reason);
        }
        other => panic!("expected close 1002, got {other:?}"),
    }
    // A text frame.
    let mut ws = connect(srv.addr);
    ws.send(Message::text("hello")).unwrap();
    let (text, code, _) = refusal(&mut ws);
    assert!(text.contains("got a text frame"), "{text}");
    assert_eq!(code, CloseCode::Policy);
    // Nesting over the budget.
    let mut deep = vec![0x81, 0xa1, b'x'];
    deep.resize(3 + 100, 0x91);
    deep.push(0xc0);
    let mut ws = connect(srv.addr);
    ws.send(Message::binary(deep)).unwrap();
    let (text, code, reason) = refusal(&mut ws);
    assert!(text.contains("nest deeper than 32"), "{text}");
    assert_eq!(code, CloseCode::Policy);
    assert!(reason.contains("decode budget"), "{reason}");
    healthy(srv.addr);
    srv.stop();
}

/// Non-finite actions are never sent, whatever the policy returns: openpi's error frame instead.
#[test]
fn non_finite_actions_are_answered_with_an_error_frame() {
    let srv = Running::start(quiet(ServeConfig::default()));
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut ws = connect(srv.addr);
        ws.send(f32_request(&[0.5, 1.0, bad])).unwrap();
        let (text, code, _) = refusal(&mut ws);
        assert!(
            text.contains("non-finite actions (1 of 3 values") && text.contains("row 0, dim 2"),
            "{text}"
        );
        assert_eq!(code, CloseCode::Error);
    }
    healthy(srv.addr);
    srv.stop();
}

// ---------------------------------------------------------------------------------------------
// A bounded, seeded mutation fuzz of the msgpack codec.

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/serve")
            .join(name),
    )
    .unwrap()
}

/// Whether rmpv itself reads `frame` as exactly one value within `depth`.
fn rmpv_accepts(frame: &[u8], depth: usize) -> bool {
    let mut rd = frame;
    rmpv::decode::read_value_with_max_depth(&mut rd, depth).is_ok() && rd.is_empty()
}

/// Offsets of the length fields in a frame (the bytes after a str/bin/array/map/ext marker).
fn length_fields(frame: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    for (i, &b) in frame.iter().enumerate() {
        let n = match b {
            0xc4 | 0xc7 | 0xd9 => 1,
            0xc5 | 0xc8 | 0xda | 0xdc | 0xde => 2,
            0xc6 | 0xc9 | 0xdb | 0xdd | 0xdf => 4,
            _ => continue,
        };
        if i + 1 + n <= frame.len() {
            out.push((i + 1, n));
        }
    }
    out
}

#[test]
fn seeded_mutation_fuzz_of_the_codec_never_panics_and_agrees_with_rmpv() {
    let limits = DecodeLimits::default();
    let mut seeds = vec![
        fixture("libero_obs.msgpack"),
        fixture("dtypes.msgpack"),
        fixture("actions.msgpack"),
    ];
    for s in &seeds {
        decode_observation(s).expect("the fixtures decode");
    }
    let big = NdArray::new(DType::U8, vec![4, 4, 3], (0..48).collect()).unwrap();
    seeds.push(encode(&Value::Map(vec![
        (Value::from("img"), big.to_value()),
        (
            Value::from("nested"),
            Value::Map(vec![(
                Value::from("l"),
                Value::Array(vec![
                    Value::from(1),
                    Value::F64(2.5),
                    Value::from("s"),
                    Value::Nil,
                ]),
            )]),
        ),
        (Value::from("ext"), Value::Ext(3, vec![1, 2, 3])),
    ])));
    let mut rng = StdRng::seed_from_u64(11);
    let mut n = 0usize;
    let mut errors = 0usize;
    let mut check = |frame: &[u8], must_fail: bool| {
        n += 1;
        let structure = check_structure(frame, &limits);
        let decoded = decode_observation_with(frame, &limits);
        // The structure walk is msgpack's grammar: it agrees with rmpv on every frame.
        if structure.is_ok() {
            assert!(rmpv_accepts(frame, limits.max_depth + 1), "{frame:x?}");
        } else if !matches!(structure, Err(CodecError::Budget(_))) {
            assert!(
                !rmpv_accepts(frame, 1024),
                "rmpv reads what the walk refused: {frame:x?}"
            );
        }
        if must_fail {
            assert!(decoded.is_err(), "a broken frame decoded: {frame:x?}");
        }
        if let Err(e) = decoded {
            errors += 1;
            assert!(!e.to_string().is_empty());
        }
    };
    let t = Instant::now();
    for seed in &seeds {
        // Every truncation fails.
        for cut in 0..seed.len() {
            check(&seed[..cut], true);
        }
        // Trailing junk fails.
        let mut junk = seed.clone();
        junk.push(0xc0);
        check(&junk, true);
        // Length fields set to larger values fail (nothing follows to fill them); any value
        // never panics.
        for (at, width) in length_fields(seed) {
            let mut m = seed.clone();
            m[at..at + width].fill(0xff);
            // a marker-looking byte inside a bin payload is not a length field: the edit
            // then leaves valid msgpack, so only what rmpv refuses must fail
            let broken = !rmpv_accepts(&m, 1024);
            check(&m, broken);
            for _ in 0..8 {
                let mut m = seed.clone();
                for b in &mut m[at..at + width] {
                    *b = rng.gen();
                }
                check(&m, false);
            }
        }
        // Random byte edits, insertions and deletions.
        for _ in 0..1500 {
            let mut m = seed.clone();
            for _ in 0..rng.gen_range(1..4) {
                let i = rng.gen_range(0..m.len());
                match rng.gen_range(0..3) {
                    0 => m[i] = rng.gen(),
                    1 => m.insert(i, rng.gen()),
                    _ => {
                        m.remove(i);
                    }
                }
                if m.is_empty() {
                    break;
                }
            }
            check(&m, false);
        }
    }
    // Deep nesting of every container kind, far past the depth limit.
    for marker in [
        &[0x91u8][..],
        &[0x81, 0xa1, b'k'],
        &[0xdc, 0, 1],
        &[0xdf, 0, 0, 0, 1, 0xc0],
    ] {
        let mut m = vec![0x81, 0xa1, b'x'];
        for _ in 0..10_000 {
            m.extend_from_slice(marker);
        }
        m.push(0xc0);
        check(&m, true);
    }
    eprintln!(
        "codec fuzz: {n} frames, {errors} refused, {:?}",
        t.elapsed()
    );
    assert!(n > 5000, "{n}");
}
