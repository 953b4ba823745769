//! The WebSocket server: accept loop, `/healthz`, the per-connection session, the model worker.
//!
//! Threads: one accept loop (the caller's thread of [`Server::run`]), one thread per connection,
//! and one model worker that owns the policy and serves every connection's requests in arrival
//! order (openpi serializes inference too). A connection thread that waits for its answer keeps
//! polling its socket, so WebSocket Pings are answered while inference runs (the client closes
//! with 1011 after 20 s without a Pong), and a client that goes away mid-request is noticed: its
//! answer is dropped, and a request still queued is skipped.

use std::collections::BTreeMap;
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{mpsc, Arc, Condvar, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use rmpv::Value;
use tungstenite::handshake::server::{ErrorResponse, Request, Response as HsResponse};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::{Message, WebSocket};

use super::codec::{self, NdArray, Observation};
use super::{Response, ServePolicy};

/// Errors of the server itself (a failed request is answered on its connection, not here).
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The listening socket could not be bound.
    #[error("cannot listen on {addr}: {source}; pick another --port or stop the process using it")]
    Bind {
        /// The address asked for.
        addr: String,
        /// The OS error.
        source: io::Error,
    },
    /// Accepting connections failed.
    #[error("accepting connections failed: {0}")]
    Accept(io::Error),
    /// The policy could not be loaded; the server stopped.
    #[error("loading the policy failed: {0}")]
    Load(String),
}

/// Settings of [`Server`]; `Default` gives what `robust-wam serve` uses.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Largest WebSocket message (and frame) accepted, in bytes; `None` for no limit. openpi's
    /// client sets no limit; multi-camera full-resolution observations are several MB.
    pub max_message_bytes: Option<usize>,
    /// If set, a client must send `Authorization: Api-Key <key>`; if `None`, any client connects.
    pub api_key: Option<String>,
    /// How long a client may take to send its HTTP request head.
    pub handshake_timeout: Duration,
    /// How often an idle connection checks for shutdown, and a waiting one polls its socket.
    pub poll_interval: Duration,
    /// Write one stderr line per connection event and request (with its latency).
    pub log: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            max_message_bytes: Some(1 << 30),
            api_key: None,
            handshake_timeout: Duration::from_secs(10),
            poll_interval: Duration::from_millis(100),
            log: true,
        }
    }
}

/// Stops a running [`Server`] from another thread (a Ctrl-C handler, a test).
#[derive(Debug, Clone)]
pub struct ShutdownHandle {
    flag: Arc<AtomicBool>,
    wake: SocketAddr,
}

impl ShutdownHandle {
    /// Ask the server to stop: it stops accepting, lets requests in flight finish, closes idle
    /// connections with 1001 (going away) and returns from [`Server::run`].
    pub fn shutdown(&self) {
        self.flag.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect_timeout(&self.wake, Duration::from_millis(500));
    }

    /// Whether shutdown was requested.
    pub fn is_shutdown(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }
}

/// A bound, not yet running, policy server.
pub struct Server {
    listener: TcpListener,
    addr: SocketAddr,
    config: ServeConfig,
    shutdown: Arc<AtomicBool>,
}

impl Server {
    /// Bind the listening socket (do this before loading the model: openpi-client 0.1.2 fails at
    /// once on "connection refused", while it waits for the metadata frame as long as needed).
    pub fn bind(
        addr: impl ToSocketAddrs + std::fmt::Debug,
        config: ServeConfig,
    ) -> Result<Server, ServeError> {
        let listener = TcpListener::bind(&addr).map_err(|source| ServeError::Bind {
            addr: format!("{addr:?}"),
            source,
        })?;
        let addr = listener.local_addr().map_err(|source| ServeError::Bind {
            addr: "the bound socket".into(),
            source,
        })?;
        Ok(Server {
            listener,
            addr,
            config,
            shutdown: Arc::new(AtomicBool::new(false)),
        })
    }

    /// The address actually bound (the port is real when 0 was asked for).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// A handle that stops [`Server::run`].
    pub fn shutdown_handle(&self) -> ShutdownHandle {
        let mut wake = self.addr;
        if wake.ip().is_unspecified() {
            wake.set_ip(match wake {
                SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
                SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
            });
        }
        ShutdownHandle {
            flag: self.shutdown.clone(),
            wake,
        }
    }

    /// Serve until shutdown. `load` runs on the model worker thread (which then owns the
    /// policy); connections are accepted and handshaken meanwhile, and get the metadata frame
    /// once the policy is ready. Returns `Err(Load)` if `load` fails (connected clients get an
    /// error frame first).
    pub fn run<P, F>(self, load: F) -> Result<(), ServeError>
    where
        P: ServePolicy,
        F: FnOnce() -> Result<P, super::BoxError> + Send + 'static,
    {
        let (job_tx, job_rx) = mpsc::channel::<Job>();
        let shared = Arc::new(Shared {
            state: Mutex::new(ModelState::Loading),
            ready: Condvar::new(),
            jobs: Mutex::new(Some(job_tx)),
            shutdown: self.shutdown.clone(),
            config: self.config.clone(),
            next_conn: AtomicU64::new(1),
            active: AtomicUsize::new(0),
        });
        let handle = self.shutdown_handle();
        let worker = {
            let shared = shared.clone();
            thread::Builder::new()
                .name("serve-model".into())
                .spawn(move || model_worker(load, job_rx, shared, handle))
                .expect("spawning the model thread")
        };
        shared.log(format_args!("listening on ws://{}", self.addr));

        let mut conns: Vec<JoinHandle<()>> = Vec::new();
        let mut accept_err = None;
        for stream in self.listener.incoming() {
            if self.shutdown.load(Ordering::SeqCst) {
                break;
            }
            match stream {
                Ok(stream) => {
                    let shared = shared.clone();
                    let id = shared.next_conn.fetch_add(1, Ordering::SeqCst);
                    conns.retain(|h| !h.is_finished());
                    conns.push(
                        thread::Builder::new()
                            .name(format!("serve-conn-{id}"))
                            .spawn(move || connection(stream, id, &shared))
                            .expect("spawning a connection thread"),
                    );
                }
                Err(e) if is_transient_accept(&e) => continue,
                Err(e) => {
                    accept_err = Some(e);
                    break;
                }
            }
        }
        self.shutdown.store(true, Ordering::SeqCst);
        for h in conns {
            let _ = h.join();
        }
        // No more requests: let the worker finish.
        shared.jobs.lock().unwrap().take();
        let failed = match &*shared.state.lock().unwrap() {
            ModelState::Failed(msg) => Some(msg.clone()),
            _ => None,
        };
        if failed.is_some() || matches!(*shared.state.lock().unwrap(), ModelState::Ready(_)) {
            let _ = worker.join();
        }
        shared.log(format_args!("server stopped"));
        if let Some(msg) = failed {
            return Err(ServeError::Load(msg));
        }
        accept_err.map_or(Ok(()), |e| Err(ServeError::Accept(e)))
    }
}

fn is_transient_accept(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::Interrupted
            | io::ErrorKind::WouldBlock
    ) || e.raw_os_error() == Some(24) // EMFILE: too many open files; keep serving the rest
}

enum ModelState {
    Loading,
    /// The encoded metadata frame.
    Ready(Arc<Vec<u8>>),
    Failed(String),
}

struct Shared {
    state: Mutex<ModelState>,
    ready: Condvar,
    jobs: Mutex<Option<mpsc::Sender<Job>>>,
    shutdown: Arc<AtomicBool>,
    config: ServeConfig,
    next_conn: AtomicU64,
    active: AtomicUsize,
}

impl Shared {
    fn log(&self, args: std::fmt::Arguments<'_>) {
        if self.config.log {
            eprintln!("[serve] {args}");
        }
    }

    fn submit(&self, job: Job) -> bool {
        match &*self.jobs.lock().unwrap() {
            Some(tx) => tx.send(job).is_ok(),
            None => false,
        }
    }
}

struct Job {
    obs: Observation,
    reply: mpsc::SyncSender<JobResult>,
    cancelled: Arc<AtomicBool>,
    enqueued: Instant,
}

struct Done {
    response: Response,
    queue_ms: f64,
    infer_ms: f64,
}

type JobResult = Result<Done, String>;

fn model_worker<P, F>(load: F, jobs: mpsc::Receiver<Job>, shared: Arc<Shared>, stop: ShutdownHandle)
where
    P: ServePolicy,
    F: FnOnce() -> Result<P, super::BoxError>,
{
    let t = Instant::now();
    let loaded = catch_unwind(AssertUnwindSafe(load))
        .unwrap_or_else(|p| Err(format!("panicked: {}", panic_message(&p)).into()));
    let policy = match loaded {
        Ok(p) => p,
        Err(e) => {
            let msg = error_chain(&*e);
            shared.log(format_args!("loading the policy failed: {msg}"));
            *shared.state.lock().unwrap() = ModelState::Failed(msg);
            shared.ready.notify_all();
            stop.shutdown();
            return;
        }
    };
    let metadata = codec::encode(&codec::json_to_msgpack(&policy.metadata()));
    shared.log(format_args!(
        "policy ready in {:.1} s; metadata {} bytes",
        t.elapsed().as_secs_f64(),
        metadata.len()
    ));
    *shared.state.lock().unwrap() = ModelState::Ready(Arc::new(metadata));
    shared.ready.notify_all();

    for job in jobs {
        if job.cancelled.load(Ordering::SeqCst) {
            continue; // its client went away while it was queued
        }
        let queue_ms = ms(job.enqueued.elapsed());
        let t = Instant::now();
        let out = catch_unwind(AssertUnwindSafe(|| policy.infer(&job.obs)));
        let infer_ms = ms(t.elapsed());
        let result = match out {
            Ok(Ok(response)) => Ok(Done {
                response,
                queue_ms,
                infer_ms,
            }),
            Ok(Err(e)) => Err(error_chain(&*e)),
            Err(p) => Err(format!("the policy panicked: {}", panic_message(&p))),
        };
        let _ = job.reply.send(result); // the client may be gone
    }
}

fn panic_message(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut msg = e.to_string();
    let mut src = e.source();
    while let Some(s) = src {
        msg.push_str(": ");
        msg.push_str(&s.to_string());
        src = s.source();
    }
    msg
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// The TCP stream with the HTTP request head we already read put back in front.
struct Replay {
    head: Vec<u8>,
    pos: usize,
    inner: TcpStream,
}

impl Read for Replay {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.pos < self.head.len() {
            let n = buf.len().min(self.head.len() - self.pos);
            buf[..n].copy_from_slice(&self.head[self.pos..self.pos + n]);
            self.pos += n;
            return Ok(n);
        }
        self.inner.read(buf)
    }
}

impl Write for Replay {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

type Ws = WebSocket<Replay>;

const MAX_HEAD: usize = 16 * 1024;

/// Read the HTTP request head (up to the blank line). `Ok(None)`: the peer closed without a
/// request (a port probe).
fn read_head(stream: &mut TcpStream) -> io::Result<Option<Vec<u8>>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let n = stream.read(&mut chunk)?;
        if n == 0 {
            return if buf.is_empty() {
                Ok(None)
            } else {
                Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "connection closed inside the request head",
                ))
            };
        }
        buf.extend_from_slice(&chunk[..n]);
        if buf.windows(4).any(|w| w == b"\r\n\r\n") {
            return Ok(Some(buf));
        }
        if buf.len() > MAX_HEAD {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                "request head over 16 KiB",
            ));
        }
    }
}

/// The request path and whether the head asks for a WebSocket upgrade.
fn inspect_head(head: &[u8]) -> (String, bool) {
    let text = String::from_utf8_lossy(head);
    let mut lines = text.split("\r\n");
    let path = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap_or("")
        .to_string();
    let upgrade = lines.any(|l| {
        l.split_once(':').is_some_and(|(name, value)| {
            name.trim().eq_ignore_ascii_case("upgrade")
                && value.trim().eq_ignore_ascii_case("websocket")
        })
    });
    (path, upgrade)
}

fn plain_http(stream: &mut TcpStream, status: &str, body: &str) {
    let reply = format!(
        "HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{body}",
        body.len()
    );
    let _ = stream.write_all(reply.as_bytes());
    let _ = stream.flush();
    let _ = stream.shutdown(Shutdown::Write);
}

/// How a connection ended (for the log line).
enum End {
    /// The client closed, or the server shut down.
    Normal(&'static str),
    /// The socket failed or the client dropped it.
    Dropped(String),
    /// We refused a request with an error frame.
    Refused,
}

fn connection(mut stream: TcpStream, id: u64, shared: &Shared) {
    let peer = stream
        .peer_addr()
        .map_or_else(|_| "?".into(), |a| a.to_string());
    let _ = stream.set_nodelay(true);
    let _ = stream.set_read_timeout(Some(shared.config.handshake_timeout));
    let head = match read_head(&mut stream) {
        Ok(Some(head)) => head,
        Ok(None) => return, // a port probe: nothing to log
        Err(e) => {
            if e.kind() == io::ErrorKind::InvalidData {
                plain_http(&mut stream, "431 Request Header Fields Too Large", "");
            }
            shared.log(format_args!("conn {id} {peer}: no request ({e})"));
            return;
        }
    };
    let (path, upgrade) = inspect_head(&head);
    if !upgrade {
        if path == "/healthz" || path.starts_with("/healthz?") {
            plain_http(&mut stream, "200 OK", "OK\n");
        } else {
            plain_http(
                &mut stream,
                "426 Upgrade Required",
                "Failed to open a WebSocket connection: this is a WebSocket policy server \
                 (openpi protocol); GET /healthz for a health check.\n",
            );
        }
        return;
    }
    let ws_config = WebSocketConfig::default()
        .max_message_size(shared.config.max_message_bytes)
        .max_frame_size(shared.config.max_message_bytes);
    let replay = Replay {
        head,
        pos: 0,
        inner: stream,
    };
    let key = shared.config.api_key.clone();
    let check_key = move |req: &Request, resp: HsResponse| -> Result<HsResponse, ErrorResponse> {
        let Some(key) = key else { return Ok(resp) };
        let given = req
            .headers()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        if given == Some(format!("Api-Key {key}").as_str()) {
            Ok(resp)
        } else {
            let mut err = ErrorResponse::new(Some(
                "missing or wrong API key: pass api_key=... to WebsocketClientPolicy".into(),
            ));
            *err.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
            Err(err)
        }
    };
    let mut ws = match tungstenite::accept_hdr_with_config(replay, check_key, Some(ws_config)) {
        Ok(ws) => ws,
        Err(e) => {
            shared.log(format_args!("conn {id} {peer}: handshake failed: {e}"));
            return;
        }
    };
    let _ = ws.get_ref().inner.set_read_timeout(None);
    let n = shared.active.fetch_add(1, Ordering::SeqCst) + 1;
    shared.log(format_args!("conn {id} {peer}: connected ({n} open)"));
    let end = session(&mut ws, id, shared);
    let n = shared.active.fetch_sub(1, Ordering::SeqCst) - 1;
    match end {
        End::Normal(why) => shared.log(format_args!("conn {id}: {why} ({n} open)")),
        End::Dropped(e) => shared.log(format_args!("conn {id}: dropped: {e} ({n} open)")),
        End::Refused => shared.log(format_args!("conn {id}: closed after an error ({n} open)")),
    }
}

/// Poll the socket without blocking: answer Pings, notice a close or a drop. A data frame here
/// (while the server owes an answer) is a protocol error.
fn poll_socket(ws: &mut Ws) -> Result<(), End> {
    let _ = ws.get_ref().inner.set_nonblocking(true);
    let result = loop {
        match ws.read() {
            Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
            Ok(Message::Close(_)) => break Err(End::Normal("client closed")),
            Ok(Message::Binary(_) | Message::Text(_)) => {
                break Err(End::Dropped(
                    "client sent a second request before the answer to the first \
                     (the protocol allows one request in flight)"
                        .into(),
                ))
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == io::ErrorKind::WouldBlock => break Ok(()),
            Err(e) => break Err(classify(e)),
        }
    };
    let _ = ws.get_ref().inner.set_nonblocking(false);
    result
}

fn classify(e: tungstenite::Error) -> End {
    match e {
        tungstenite::Error::ConnectionClosed | tungstenite::Error::AlreadyClosed => {
            End::Normal("client closed")
        }
        tungstenite::Error::Protocol(
            tungstenite::error::ProtocolError::ResetWithoutClosingHandshake,
        ) => End::Normal("client went away without a close frame"),
        other => End::Dropped(other.to_string()),
    }
}

/// Send a text error frame, then close with 1011 as openpi does; drain until the close completes.
fn refuse(ws: &mut Ws, msg: &str) -> End {
    let _ = ws.send(Message::text(msg));
    let _ = ws.close(Some(CloseFrame {
        code: CloseCode::Error,
        reason: "Internal server error. Reason included in previous frame.".into(),
    }));
    let _ = ws
        .get_ref()
        .inner
        .set_read_timeout(Some(Duration::from_secs(2)));
    while ws.read().is_ok() {}
    End::Refused
}

fn session(ws: &mut Ws, id: u64, shared: &Shared) -> End {
    // The metadata frame goes out once the policy is ready; Pings are answered meanwhile.
    let metadata = loop {
        {
            let state = shared.state.lock().unwrap();
            let (state, _) = shared
                .ready
                .wait_timeout_while(state, shared.config.poll_interval, |s| {
                    matches!(s, ModelState::Loading)
                })
                .unwrap();
            match &*state {
                ModelState::Ready(m) => break m.clone(),
                ModelState::Failed(msg) => {
                    let msg = format!("the server could not load its policy: {msg}");
                    drop(state);
                    return refuse(ws, &msg);
                }
                ModelState::Loading => {}
            }
        }
        if shared.shutdown.load(Ordering::SeqCst) {
            return close_going_away(ws);
        }
        if let Err(end) = poll_socket(ws) {
            return end;
        }
    };
    if let Err(e) = ws.send(Message::binary(metadata.to_vec())) {
        return classify(e);
    }

    let poll = shared.config.poll_interval;
    let _ = ws.get_ref().inner.set_read_timeout(Some(poll));
    let mut prev_total_ms: Option<f64> = None;
    let mut n_req = 0u64;
    loop {
        let frame = match ws.read() {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Text(_)) => {
                return refuse(
                    ws,
                    "got a text frame; send each observation as one binary frame holding a \
                     msgpack map (openpi_client.msgpack_numpy.packb)",
                )
            }
            Ok(Message::Close(_)) => {
                // tungstenite queued the close reply; flush it.
                let _ = ws.flush();
                return End::Normal("client closed");
            }
            Ok(_) => continue,
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                if shared.shutdown.load(Ordering::SeqCst) {
                    return close_going_away(ws);
                }
                continue;
            }
            Err(e) => return classify(e),
        };
        let t0 = Instant::now();
        n_req += 1;
        let obs = match codec::decode_observation(&frame) {
            Ok(obs) => obs,
            Err(e) => {
                shared.log(format_args!("conn {id} req {n_req}: refused: {e}"));
                return refuse(ws, &format!("malformed observation: {e}"));
            }
        };
        drop(frame);
        let decode_ms = ms(t0.elapsed());
        let (reply_tx, reply_rx) = mpsc::sync_channel(1);
        let cancelled = Arc::new(AtomicBool::new(false));
        let job = Job {
            obs,
            reply: reply_tx,
            cancelled: cancelled.clone(),
            enqueued: Instant::now(),
        };
        if !shared.submit(job) {
            return close_going_away(ws);
        }
        let done = loop {
            match reply_rx.recv_timeout(poll) {
                Ok(r) => break r,
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if let Err(end) = poll_socket(ws) {
                        cancelled.store(true, Ordering::SeqCst);
                        shared.log(format_args!(
                            "conn {id} req {n_req}: client left before its answer"
                        ));
                        return end;
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    break Err("the model worker stopped".into())
                }
            }
        };
        let done = match done {
            Ok(d) => d,
            Err(msg) => {
                shared.log(format_args!("conn {id} req {n_req}: refused: {msg}"));
                return refuse(ws, &msg);
            }
        };
        let t_enc = Instant::now();
        let bytes = match encode_response(&done, decode_ms, prev_total_ms) {
            Ok(b) => b,
            Err(msg) => return refuse(ws, &msg),
        };
        if let Err(e) = ws.send(Message::binary(bytes)) {
            return classify(e);
        }
        let total_ms = ms(t0.elapsed());
        shared.log(format_args!(
            "conn {id} req {n_req}: actions {}x{} | decode {decode_ms:.2} ms, queue {:.2} ms, \
             infer {:.2} ms, encode+send {:.2} ms, total {total_ms:.2} ms",
            done.response.horizon,
            done.response.action_dim,
            done.queue_ms,
            done.infer_ms,
            ms(t_enc.elapsed()),
        ));
        prev_total_ms = Some(total_ms);
    }
}

fn close_going_away(ws: &mut Ws) -> End {
    let _ = ws.close(Some(CloseFrame {
        code: CloseCode::Away,
        reason: "server shutting down".into(),
    }));
    let _ = ws
        .get_ref()
        .inner
        .set_read_timeout(Some(Duration::from_secs(2)));
    while ws.read().is_ok() {}
    End::Normal("closed: server shutting down")
}

fn timing_map(entries: &BTreeMap<String, f64>) -> Value {
    Value::Map(
        entries
            .iter()
            .map(|(k, v)| (Value::from(k.as_str()), Value::F64(*v)))
            .collect(),
    )
}

/// `{"actions": <f4 [H, A], "policy_timing": {...}, "server_timing": {...}}`.
fn encode_response(
    done: &Done,
    decode_ms: f64,
    prev_total_ms: Option<f64>,
) -> Result<Vec<u8>, String> {
    let r = &done.response;
    let actions = NdArray::from_f32(vec![r.horizon, r.action_dim], &r.actions).map_err(|e| {
        format!("the policy returned a malformed action chunk: {e} (a server bug, please report)")
    })?;
    let mut server = BTreeMap::new();
    server.insert("infer_ms".to_string(), done.infer_ms);
    server.insert("queue_ms".to_string(), done.queue_ms);
    server.insert("decode_ms".to_string(), decode_ms);
    if let Some(p) = prev_total_ms {
        server.insert("prev_total_ms".to_string(), p);
    }
    let mut policy = r.policy_timing.clone();
    policy
        .entry("infer_ms".to_string())
        .or_insert(done.infer_ms);
    Ok(codec::encode(&Value::Map(vec![
        (Value::from("actions"), actions.to_value()),
        (Value::from("policy_timing"), timing_map(&policy)),
        (Value::from("server_timing"), timing_map(&server)),
    ])))
}
