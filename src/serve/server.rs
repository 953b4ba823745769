//! The WebSocket server: accept loop, `/healthz`, the per-connection session, the model worker.
//!
//! Threads: one accept loop (the caller's thread of [`Server::run`]), one thread per connection,
//! and one model worker that owns the policy and serves every connection's requests in arrival
//! order (openpi serializes inference too). A connection thread that waits for its answer keeps
//! polling its socket, so WebSocket Pings are answered while inference runs (the client closes
//! with 1011 after 20 s without a Pong), and a client that goes away mid-request is noticed: its
//! answer is dropped, and a request still queued is skipped.
//!
//! Limits against hostile or broken clients (docs/serve.md, "Threat model"): at most
//! [`ServeConfig::max_connections`] connection threads (more get HTTP 503 from one refuser
//! thread), a total deadline for the HTTP request head, a message size limit (close 1009), a
//! decode budget per message ([`codec::DecodeLimits`]), HTTP 400 for malformed upgrades, close
//! codes with reasons for every WebSocket-level refusal, and back-off when `accept` fails for
//! lack of file descriptors.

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

use super::codec::{self, CodecError, DecodeLimits, NdArray, Observation};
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

/// The default [`ServeConfig::max_message_bytes`]: 8 MiB. A LIBERO observation (two 224² uint8
/// images and 8 float64) is 0.3 MB; three 640×480 uint8 cameras are 2.8 MB; three 1280×720
/// cameras are 8.3 MB (7.9 MiB).
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 8 << 20;

/// The default [`ServeConfig::max_connections`].
pub const DEFAULT_MAX_CONNECTIONS: usize = 64;

/// Settings of [`Server`]; `Default` gives what `robust-wam serve` uses.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Largest WebSocket message (and frame) accepted, in bytes; `None` for no limit. A larger
    /// one is refused with a text frame and close 1009 (message too big), without reading it.
    pub max_message_bytes: Option<usize>,
    /// The decode budget of each message (values, nesting depth).
    pub decode_limits: DecodeLimits,
    /// Most connections at once (handshaking or in a session); one more gets HTTP 503.
    pub max_connections: usize,
    /// If set, a client must send `Authorization: Api-Key <key>`; if `None`, any client connects.
    pub api_key: Option<String>,
    /// Total time a client may take to send its whole HTTP request head (not per read: a head
    /// dripped in byte by byte is cut at this deadline).
    pub handshake_timeout: Duration,
    /// How often an idle connection checks for shutdown, and a waiting one polls its socket.
    pub poll_interval: Duration,
    /// Write one stderr line per connection event and request (with its latency).
    pub log: bool,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            max_message_bytes: Some(DEFAULT_MAX_MESSAGE_BYTES),
            decode_limits: DecodeLimits::default(),
            max_connections: DEFAULT_MAX_CONNECTIONS,
            api_key: None,
            handshake_timeout: Duration::from_secs(5),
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
            open: AtomicUsize::new(0),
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

        let (refuse_tx, refuse_rx) = mpsc::sync_channel::<TcpStream>(REFUSER_QUEUE);
        let refuser = {
            let shared = shared.clone();
            thread::Builder::new()
                .name("serve-refuser".into())
                .spawn(move || refuser(refuse_rx, &shared))
                .expect("spawning the refuser thread")
        };
        let mut conns: Vec<JoinHandle<()>> = Vec::new();
        let mut accept_err = None;
        let mut backoff = Backoff::default();
        let mut refused_in_burst = 0u64;
        let cap = self.config.max_connections.max(1);
        loop {
            if self.shutdown.load(Ordering::SeqCst) {
                break;
            }
            let stream = match self.listener.accept() {
                Ok((stream, _)) => stream,
                Err(e) if is_fd_exhaustion(&e) => {
                    backoff.failed(&e, &shared);
                    continue;
                }
                Err(e) if is_transient_accept(&e) => continue,
                Err(e) => {
                    accept_err = Some(e);
                    break;
                }
            };
            backoff.recovered(&shared);
            if self.shutdown.load(Ordering::SeqCst) {
                break;
            }
            let open = shared.open.load(Ordering::SeqCst);
            if open >= cap {
                if refused_in_burst == 0 {
                    shared.log(format_args!(
                        "connection limit reached ({open} open, --max-connections {cap}): \
                         refusing new connections with HTTP 503 (logged once until one is \
                         accepted again)"
                    ));
                }
                refused_in_burst += 1;
                // A full refuser queue: close at once, without an answer.
                let _ = refuse_tx.try_send(stream);
                continue;
            }
            if refused_in_burst > 0 {
                shared.log(format_args!(
                    "accepting again; {refused_in_burst} connections were refused at the limit"
                ));
                refused_in_burst = 0;
            }
            let id = shared.next_conn.fetch_add(1, Ordering::SeqCst);
            conns.retain(|h| !h.is_finished());
            let guard = OpenGuard::new(shared.clone());
            let spawned = thread::Builder::new()
                .name(format!("serve-conn-{id}"))
                .spawn(move || connection(stream, id, &guard.0));
            match spawned {
                Ok(h) => conns.push(h),
                Err(e) => {
                    // Out of threads or memory: the closure (stream, guard) is dropped.
                    shared.log(format_args!("conn {id}: cannot start its thread: {e}"));
                    thread::sleep(Duration::from_millis(50));
                }
            }
        }
        self.shutdown.store(true, Ordering::SeqCst);
        drop(refuse_tx);
        for h in conns {
            let _ = h.join();
        }
        let _ = refuser.join();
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
    )
}

/// `accept` failed for lack of a resource that frees up when connections close: EMFILE
/// (process fd limit), ENFILE (system fd limit), ENOBUFS, ENOMEM. The pending connection stays
/// in the backlog, so retrying at once spins; [`Backoff`] sleeps instead.
fn is_fd_exhaustion(e: &io::Error) -> bool {
    matches!(e.raw_os_error(), Some(24 | 23 | 105 | 12))
}

/// Exponential back-off of the accept loop while `accept` fails for lack of fds: 5 ms doubling
/// to 500 ms, one log line per burst.
#[derive(Default)]
struct Backoff {
    errors: u64,
    since: Option<Instant>,
    delay: Duration,
}

const BACKOFF_MIN: Duration = Duration::from_millis(5);
const BACKOFF_MAX: Duration = Duration::from_millis(500);

impl Backoff {
    fn failed(&mut self, e: &io::Error, shared: &Shared) {
        if self.errors == 0 {
            self.since = Some(Instant::now());
            self.delay = BACKOFF_MIN;
            shared.log(format_args!(
                "accepting a connection failed: {e} ({} connections open); retrying with \
                 back-off up to {} ms (logged once until accepting works again); raise the \
                 limit (ulimit -n) or lower --max-connections",
                shared.open.load(Ordering::SeqCst),
                BACKOFF_MAX.as_millis()
            ));
        }
        self.errors += 1;
        thread::sleep(self.delay);
        self.delay = (self.delay * 2).min(BACKOFF_MAX);
    }

    fn recovered(&mut self, shared: &Shared) {
        if self.errors > 0 {
            let secs = self.since.map_or(0.0, |t| t.elapsed().as_secs_f64());
            shared.log(format_args!(
                "accepting again after {} failed accepts over {secs:.1} s",
                self.errors
            ));
            *self = Backoff::default();
        }
    }
}

/// Counts a connection thread in [`Shared::open`] for as long as it lives.
struct OpenGuard(Arc<Shared>);

impl OpenGuard {
    fn new(shared: Arc<Shared>) -> Self {
        shared.open.fetch_add(1, Ordering::SeqCst);
        OpenGuard(shared)
    }
}

impl Drop for OpenGuard {
    fn drop(&mut self) {
        self.0.open.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Refused connections waiting for their 503; more are closed without an answer.
const REFUSER_QUEUE: usize = 16;

/// How long the refuser gives one refused client to send its request head, and to read the 503.
const REFUSER_DEADLINE: Duration = Duration::from_secs(1);

/// Answers connections over the limit with HTTP 503, one at a time, on one thread: it reads
/// the request head first (within [`REFUSER_DEADLINE`]) so that closing does not reset the
/// connection before the client has read the answer.
fn refuser(rx: mpsc::Receiver<TcpStream>, shared: &Shared) {
    for mut stream in rx {
        let _ = stream.set_write_timeout(Some(REFUSER_DEADLINE));
        let _ = read_head(&mut stream, Instant::now() + REFUSER_DEADLINE);
        let body = format!(
            "the server is at its connection limit ({} connections, --max-connections); \
             retry later\n",
            shared.config.max_connections
        );
        http_reply(
            &mut stream,
            "503 Service Unavailable",
            &[("Retry-After", "5")],
            &body,
        );
        drain(&mut stream, Instant::now() + REFUSER_DEADLINE);
    }
}

/// Read and discard what the peer still sends, until it closes or `deadline` (so that our
/// close does not turn into a reset that destroys the answer we just sent).
fn drain(stream: &mut TcpStream, deadline: Instant) {
    let mut buf = [0u8; 16 * 1024];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() || stream.set_read_timeout(Some(left)).is_err() {
            return;
        }
        match stream.read(&mut buf) {
            Ok(0) | Err(_) => return,
            Ok(_) => {}
        }
    }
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
    /// Sessions (handshake done).
    active: AtomicUsize,
    /// Connection threads (handshaking or in a session), held to `max_connections`.
    open: AtomicUsize,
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

/// Read the HTTP request head (up to the blank line) by `deadline`, however the client spreads
/// it over reads. `Ok(None)`: the peer closed without a request (a port probe).
fn read_head(stream: &mut TcpStream, deadline: Instant) -> io::Result<Option<Vec<u8>>> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 2048];
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Err(io::Error::new(
                io::ErrorKind::TimedOut,
                format!(
                    "request head incomplete at the deadline ({} bytes)",
                    buf.len()
                ),
            ));
        }
        stream.set_read_timeout(Some(left))?;
        let n = match stream.read(&mut chunk) {
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                continue; // the deadline check above ends it
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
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
        // Only the new bytes (and the 3 before them) can complete the blank line.
        let from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if buf[from..].windows(4).any(|w| w == b"\r\n\r\n") {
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

/// The parts of a request head the server looks at.
struct Head {
    method: String,
    path: String,
    version: String,
    /// (lower-case name, trimmed value)
    headers: Vec<(String, String)>,
}

impl Head {
    fn parse(head: &[u8]) -> Head {
        let text = String::from_utf8_lossy(head);
        let mut lines = text.split("\r\n");
        let mut first = lines.next().unwrap_or("").split_whitespace();
        let method = first.next().unwrap_or("").to_string();
        let path = first.next().unwrap_or("").to_string();
        let version = first.next().unwrap_or("").to_string();
        let headers = lines
            .filter_map(|l| l.split_once(':'))
            .map(|(n, v)| (n.trim().to_ascii_lowercase(), v.trim().to_string()))
            .collect();
        Head {
            method,
            path,
            version,
            headers,
        }
    }

    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| v.as_str())
    }

    /// Whether the head asks for a WebSocket upgrade (`Upgrade: websocket`).
    fn is_upgrade(&self) -> bool {
        self.header("upgrade")
            .is_some_and(|v| v.eq_ignore_ascii_case("websocket"))
    }

    /// Why this upgrade request is malformed (RFC 6455 §4.2.1), or `None` if it is well formed.
    fn upgrade_problem(&self) -> Option<String> {
        if self.method != "GET" {
            return Some(format!(
                "a WebSocket upgrade must be a GET, got {:?}",
                self.method
            ));
        }
        if self.version != "HTTP/1.1" {
            return Some(format!(
                "a WebSocket upgrade must be HTTP/1.1, got {:?}",
                self.version
            ));
        }
        let connection_upgrade = self.header("connection").is_some_and(|v| {
            v.split([' ', ','])
                .any(|t| t.eq_ignore_ascii_case("upgrade"))
        });
        if !connection_upgrade {
            return Some("the upgrade request has no `Connection: Upgrade` header".into());
        }
        match self.header("sec-websocket-version") {
            Some("13") => {}
            Some(v) => {
                return Some(format!(
                    "Sec-WebSocket-Version {v:?} is not supported; this server speaks 13 (RFC 6455)"
                ))
            }
            None => {
                return Some(
                    "the upgrade request has no Sec-WebSocket-Version header (send 13)".into(),
                )
            }
        }
        match self.header("sec-websocket-key") {
            None => Some("the upgrade request has no Sec-WebSocket-Key header".into()),
            Some(k) if !is_websocket_key(k) => Some(format!(
                "Sec-WebSocket-Key {k:?} is not 16 base64-encoded bytes (RFC 6455 §4.1)"
            )),
            Some(_) => None,
        }
    }
}

/// A Sec-WebSocket-Key: 16 bytes in canonical base64 (24 chars, `==`-padded).
fn is_websocket_key(k: &str) -> bool {
    const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let b = k.as_bytes();
    if b.len() != 24 || &b[22..] != b"==" {
        return false;
    }
    let mut last = 0;
    for &c in &b[..22] {
        match ALPHABET.iter().position(|&a| a == c) {
            Some(v) => last = v,
            None => return false,
        }
    }
    // The last char carries 2 data bits; canonical base64 leaves the other 4 zero.
    last & 0x0f == 0
}

fn http_reply(stream: &mut TcpStream, status: &str, headers: &[(&str, &str)], body: &str) {
    let mut reply = format!("HTTP/1.1 {status}\r\n");
    for (n, v) in headers {
        reply.push_str(&format!("{n}: {v}\r\n"));
    }
    reply.push_str(&format!(
        "Content-Type: text/plain; charset=utf-8\r\nContent-Length: {}\r\n\
         Connection: close\r\n\r\n{body}",
        body.len()
    ));
    let _ = stream.write_all(reply.as_bytes());
    let _ = stream.flush();
    let _ = stream.shutdown(Shutdown::Write);
}

fn plain_http(stream: &mut TcpStream, status: &str, body: &str) {
    http_reply(stream, status, &[], body);
}

/// How a connection ended (for the log line).
enum End {
    /// The client closed, or the server shut down.
    Normal(&'static str),
    /// The socket failed or the client dropped it.
    Dropped(String),
    /// We refused a request with an error frame.
    Refused,
    /// We closed the connection with this close code and reason (and maybe a text frame).
    Closed(u16, String),
}

/// Longest close reason (a close frame's payload is at most 125 bytes, 2 are the code).
const MAX_CLOSE_REASON: usize = 123;

/// How long a write may block (a client that stops reading its socket is dropped).
const WRITE_TIMEOUT: Duration = Duration::from_secs(30);

fn connection(mut stream: TcpStream, id: u64, shared: &Shared) {
    let peer = stream
        .peer_addr()
        .map_or_else(|_| "?".into(), |a| a.to_string());
    let _ = stream.set_nodelay(true);
    let _ = stream.set_write_timeout(Some(WRITE_TIMEOUT));
    let deadline = Instant::now() + shared.config.handshake_timeout;
    let head = match read_head(&mut stream, deadline) {
        Ok(Some(head)) => head,
        Ok(None) => return, // a port probe: nothing to log
        Err(e) => {
            match e.kind() {
                io::ErrorKind::InvalidData => {
                    plain_http(&mut stream, "431 Request Header Fields Too Large", "")
                }
                io::ErrorKind::TimedOut => plain_http(
                    &mut stream,
                    "408 Request Timeout",
                    &format!(
                        "the request head did not arrive within {:.1} s\n",
                        shared.config.handshake_timeout.as_secs_f64()
                    ),
                ),
                _ => {}
            }
            shared.log(format_args!("conn {id} {peer}: no request ({e})"));
            return;
        }
    };
    let parsed = Head::parse(&head);
    let path = parsed.path.as_str();
    if parsed.is_upgrade() {
        if let Some(problem) = parsed.upgrade_problem() {
            shared.log(format_args!(
                "conn {id} {peer}: bad upgrade request: {problem}"
            ));
            http_reply(
                &mut stream,
                "400 Bad Request",
                &[("Sec-WebSocket-Version", "13")],
                &format!("{problem}\n"),
            );
            drain(&mut stream, Instant::now() + Duration::from_secs(1));
            return;
        }
    } else {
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
    let _ = stream.set_read_timeout(None);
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
        End::Closed(code, why) => shared.log(format_args!(
            "conn {id}: closed with {code}: {why} ({n} open)"
        )),
    }
}

/// Poll the socket without blocking: answer Pings, notice a close or a drop. A data frame here
/// (while the server owes an answer) is a protocol error.
fn poll_socket(ws: &mut Ws) -> Result<(), End> {
    let blocking = |ws: &mut Ws| {
        let _ = ws.get_ref().inner.set_nonblocking(false);
    };
    let _ = ws.get_ref().inner.set_nonblocking(true);
    loop {
        match ws.read() {
            Ok(Message::Ping(_) | Message::Pong(_) | Message::Frame(_)) => continue,
            Ok(Message::Close(_)) => {
                blocking(ws);
                return Err(End::Normal("client closed"));
            }
            Ok(Message::Binary(_) | Message::Text(_)) => {
                return Err(close_with(
                    ws,
                    CloseCode::Policy,
                    Some(
                        "got a second request before the answer to the first; openpi's protocol \
                         allows one request in flight per connection (wait for each answer)",
                    ),
                    "second request while one is in flight",
                ))
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == io::ErrorKind::WouldBlock => {
                blocking(ws);
                return Ok(());
            }
            Err(e) => {
                blocking(ws);
                return Err(read_error(ws, e));
            }
        }
    }
}

/// What to do after `ws.read()` failed: answer size and protocol violations with a close code
/// and reason, report the rest.
fn read_error(ws: &mut Ws, e: tungstenite::Error) -> End {
    use tungstenite::error::{CapacityError, ProtocolError};
    match e {
        tungstenite::Error::Capacity(CapacityError::MessageTooLong { size, max_size }) => {
            let text = format!(
                "the message is {size} bytes, over this server's limit of {max_size} bytes \
                 ({:.1} MiB); send smaller observations, or start the server with a larger \
                 --max-message-mib",
                max_size as f64 / f64::from(1u32 << 20)
            );
            close_with(
                ws,
                CloseCode::Size,
                Some(&text),
                &format!("message too big: {size} > {max_size} bytes (--max-message-mib)"),
            )
        }
        tungstenite::Error::Capacity(other) => close_with(
            ws,
            CloseCode::Size,
            None,
            &format!("{other} (--max-message-mib)"),
        ),
        tungstenite::Error::Protocol(ProtocolError::ResetWithoutClosingHandshake) => {
            End::Normal("client went away without a close frame")
        }
        tungstenite::Error::Protocol(p) => close_with(
            ws,
            CloseCode::Protocol,
            None,
            &format!("WebSocket protocol error: {p}"),
        ),
        tungstenite::Error::Utf8(e) => close_with(
            ws,
            CloseCode::Invalid,
            None,
            &format!("text frame is not UTF-8: {e}"),
        ),
        other => classify(other),
    }
}

/// Cut `s` to at most `max` bytes on a char boundary.
fn truncate_utf8(s: &str, max: usize) -> String {
    if s.len() <= max {
        return s.to_string();
    }
    let mut end = max;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    s[..end].to_string()
}

/// How long a connection closed by us keeps draining what the client still sends.
const CLOSE_DRAIN: Duration = Duration::from_secs(2);

/// Send an optional text frame (openpi's clients raise it as the error), then a close frame
/// with `code` and `reason`; then read no more WebSocket frames (the stream may be mid-frame,
/// e.g. after an oversize header) but drain the raw socket, so the client reads both frames
/// instead of a reset.
fn close_with(ws: &mut Ws, code: CloseCode, text: Option<&str>, reason: &str) -> End {
    let _ = ws.get_ref().inner.set_nonblocking(false);
    if let Some(t) = text {
        let _ = ws.send(Message::text(t));
    }
    let reason = truncate_utf8(reason, MAX_CLOSE_REASON);
    let _ = ws.close(Some(CloseFrame {
        code,
        reason: reason.clone().into(),
    }));
    let _ = ws.flush();
    let inner = &mut ws.get_mut().inner;
    let _ = inner.shutdown(Shutdown::Write);
    drain(inner, Instant::now() + CLOSE_DRAIN);
    End::Closed(u16::from(code), reason)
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

/// Send a text error frame, then close with 1011 as openpi does (and drain, see [`close_with`]).
fn refuse(ws: &mut Ws, msg: &str) -> End {
    close_with(
        ws,
        CloseCode::Error,
        Some(msg),
        "Internal server error. Reason included in previous frame.",
    );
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
                shared.log(format_args!("conn {id}: refused a text frame"));
                return close_with(
                    ws,
                    CloseCode::Policy,
                    Some(
                        "got a text frame; send each observation as one binary frame holding a \
                         msgpack map (openpi_client.msgpack_numpy.packb)",
                    ),
                    "text frame: observations are binary msgpack frames",
                );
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
            Err(e) => return read_error(ws, e),
        };
        let t0 = Instant::now();
        n_req += 1;
        let obs = match codec::decode_observation_with(&frame, &shared.config.decode_limits) {
            Ok(obs) => obs,
            Err(e @ CodecError::Budget(_)) => {
                shared.log(format_args!("conn {id} req {n_req}: refused: {e}"));
                return close_with(
                    ws,
                    CloseCode::Policy,
                    Some(&format!("malformed observation: {e}")),
                    "observation over the decode budget",
                );
            }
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
            Err(msg) => {
                shared.log(format_args!("conn {id} req {n_req}: refused: {msg}"));
                return refuse(ws, &msg);
            }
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
    close_with(ws, CloseCode::Away, None, "server shutting down");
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

/// Refuse an action chunk with NaN or ±inf values: a robot must never be sent one. Checked here,
/// for every [`ServePolicy`], whatever the policy itself checks.
fn check_finite(r: &Response) -> Result<(), String> {
    let bad = r.actions.iter().filter(|v| !v.is_finite()).count();
    if bad == 0 {
        return Ok(());
    }
    let first = r.actions.iter().position(|v| !v.is_finite()).unwrap_or(0);
    let a = r.action_dim.max(1);
    Err(format!(
        "the policy returned non-finite actions ({bad} of {} values are NaN or infinite, the \
         first at row {}, dim {}: {}); the server does not send them. The checkpoint's weights \
         or action statistics are probably non-finite: check the export (robust-wam export) or \
         the training run that wrote it",
        r.actions.len(),
        first / a,
        first % a,
        r.actions[first]
    ))
}

/// `{"actions": <f4 [H, A], "policy_timing": {...}, "server_timing": {...}}`.
fn encode_response(
    done: &Done,
    decode_ms: f64,
    prev_total_ms: Option<f64>,
) -> Result<Vec<u8>, String> {
    let r = &done.response;
    check_finite(r)?;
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
