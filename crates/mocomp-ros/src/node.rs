//! A ROS 1 node: registration with the master, the slave API (so the master
//! and other nodes can reach us), TCPROS publishers and subscribers. Each
//! connection runs on its own thread; subscribers hand raw messages to the
//! caller through a bounded queue (oldest dropped and counted when full).

use crate::msg::RosMessage;
use crate::tcpros::{decode_header, encode_header, field, read_frame, write_frame};
use crate::xmlrpc::{self, s, Value};
use crate::RosError;
use std::collections::{HashMap, HashSet, VecDeque};
use std::io::Read;
use std::marker::PhantomData;
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// How to reach the master and how others reach us.
#[derive(Debug, Clone)]
pub struct NodeOptions {
    /// `ROS_MASTER_URI`, e.g. `http://localhost:11311/`.
    pub master_uri: String,
    /// The node's name (a leading `/` is added if missing).
    pub name: String,
    /// Host name or IP other nodes use to reach us (`ROS_IP`/`ROS_HOSTNAME`).
    pub host: String,
    /// Timeout of each XML-RPC call and connection attempt.
    pub timeout: Duration,
}

impl NodeOptions {
    /// Options for a node named `name` talking to the master at `master_uri`,
    /// reachable on loopback.
    pub fn new(master_uri: &str, name: &str) -> Self {
        NodeOptions {
            master_uri: master_uri.to_string(),
            name: name.to_string(),
            host: "127.0.0.1".into(),
            timeout: Duration::from_secs(2),
        }
    }
}

/// Resolves a topic name to a global one (`oct_b_scan` -> `/oct_b_scan`).
pub fn resolve(name: &str) -> String {
    if name.starts_with('/') {
        name.to_string()
    } else {
        format!("/{name}")
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

struct PubShared {
    topic: String,
    ty: &'static str,
    md5: &'static str,
    definition: &'static str,
    port: u16,
    latch: bool,
    conns: Mutex<Vec<TcpStream>>,
    last: Mutex<Option<Vec<u8>>>,
}

struct SubShared {
    topic: String,
    ty: &'static str,
    md5: &'static str,
    definition: &'static str,
    capacity: usize,
    queue: Mutex<VecDeque<Vec<u8>>>,
    ready: Condvar,
    dropped: AtomicU64,
    connected: Mutex<HashSet<String>>,
    streams: Mutex<Vec<TcpStream>>,
}

struct Inner {
    opts: NodeOptions,
    caller_id: String,
    caller_api: String,
    stop: Arc<AtomicBool>,
    pubs: Mutex<HashMap<String, Arc<PubShared>>>,
    subs: Mutex<HashMap<String, Arc<SubShared>>>,
}

/// A ROS 1 node. Dropping it unregisters from the master and closes every
/// connection.
pub struct Node {
    inner: Arc<Inner>,
}

/// Publishes messages of type `T` on one topic.
pub struct Publisher<T: RosMessage> {
    shared: Arc<PubShared>,
    buf: Vec<u8>,
    _t: PhantomData<T>,
}

/// Receives messages of type `T` from one topic.
pub struct Subscriber<T: RosMessage> {
    shared: Arc<SubShared>,
    _t: PhantomData<T>,
}

impl Node {
    /// Starts the slave API and checks that the master answers.
    pub fn new(opts: NodeOptions) -> Result<Node, RosError> {
        let name = resolve(&opts.name);
        let listener = TcpListener::bind("0.0.0.0:0").map_err(|e| RosError::Io {
            peer: "slave API listener".into(),
            source: e,
        })?;
        let port = listener
            .local_addr()
            .map_err(|e| RosError::Io {
                peer: "slave API listener".into(),
                source: e,
            })?
            .port();
        let inner = Arc::new(Inner {
            caller_api: format!("http://{}:{port}/", opts.host),
            caller_id: name,
            opts,
            stop: Arc::new(AtomicBool::new(false)),
            pubs: Mutex::new(HashMap::new()),
            subs: Mutex::new(HashMap::new()),
        });
        // The master must answer before anything else happens.
        let uri = inner.opts.master_uri.clone();
        xmlrpc::call(&uri, "getPid", &[s(&inner.caller_id)], inner.opts.timeout)?
            .ros_result("getPid")?;
        let weak = Arc::downgrade(&inner);
        let handler = Arc::new(move |m: &str, p: &[Value]| match weak.upgrade() {
            Some(i) => slave_api(&i, m, p),
            None => Value::Array(vec![Value::Int(-1), s("node is shut down"), Value::Int(0)]),
        });
        let stop = inner.stop.clone();
        std::thread::Builder::new()
            .name("ros-slave-api".into())
            .spawn(move || xmlrpc::serve(listener, handler, stop))
            .map_err(|e| RosError::Io {
                peer: "slave API thread".into(),
                source: e,
            })?;
        Ok(Node { inner })
    }

    /// The node's resolved name.
    pub fn name(&self) -> &str {
        &self.inner.caller_id
    }

    fn master(&self, method: &str, params: &[Value]) -> Result<Value, RosError> {
        xmlrpc::call(
            &self.inner.opts.master_uri,
            method,
            params,
            self.inner.opts.timeout,
        )?
        .ros_result(method)
    }

    /// Advertises `topic`. With `latch`, late subscribers get the last message.
    pub fn advertise<T: RosMessage>(
        &self,
        topic: &str,
        latch: bool,
    ) -> Result<Publisher<T>, RosError> {
        let topic = resolve(topic);
        let io = |e| RosError::Io {
            peer: format!("publisher listener for {topic}"),
            source: e,
        };
        let listener = TcpListener::bind("0.0.0.0:0").map_err(io)?;
        let port = listener.local_addr().map_err(io)?.port();
        listener.set_nonblocking(true).map_err(io)?;
        let shared = Arc::new(PubShared {
            topic: topic.clone(),
            ty: T::TYPE,
            md5: T::MD5,
            definition: T::DEFINITION,
            port,
            latch,
            conns: Mutex::new(Vec::new()),
            last: Mutex::new(None),
        });
        lock(&self.inner.pubs).insert(topic.clone(), shared.clone());
        let sh = shared.clone();
        let stop = self.inner.stop.clone();
        let caller = self.inner.caller_id.clone();
        std::thread::spawn(move || accept_subscribers(listener, sh, stop, caller));
        self.master(
            "registerPublisher",
            &[
                s(&self.inner.caller_id),
                s(&topic),
                s(T::TYPE),
                s(&self.inner.caller_api),
            ],
        )?;
        Ok(Publisher {
            shared,
            buf: Vec::new(),
            _t: PhantomData,
        })
    }

    /// Subscribes to `topic`, keeping at most `capacity` unread messages.
    pub fn subscribe<T: RosMessage>(
        &self,
        topic: &str,
        capacity: usize,
    ) -> Result<Subscriber<T>, RosError> {
        let topic = resolve(topic);
        let shared = Arc::new(SubShared {
            topic: topic.clone(),
            ty: T::TYPE,
            md5: T::MD5,
            definition: T::DEFINITION,
            capacity: capacity.max(1),
            queue: Mutex::new(VecDeque::new()),
            ready: Condvar::new(),
            dropped: AtomicU64::new(0),
            connected: Mutex::new(HashSet::new()),
            streams: Mutex::new(Vec::new()),
        });
        lock(&self.inner.subs).insert(topic.clone(), shared.clone());
        let pubs = self.master(
            "registerSubscriber",
            &[
                s(&self.inner.caller_id),
                s(&topic),
                s(T::TYPE),
                s(&self.inner.caller_api),
            ],
        )?;
        connect_publishers(&self.inner, &shared, &pubs);
        Ok(Subscriber {
            shared,
            _t: PhantomData,
        })
    }

    /// Unregisters everything and closes all connections (also on drop).
    pub fn shutdown(&self) {
        if self.inner.stop.swap(true, Ordering::SeqCst) {
            return;
        }
        let t = Duration::from_millis(500);
        let uri = &self.inner.opts.master_uri;
        let id = &self.inner.caller_id;
        let api = &self.inner.caller_api;
        for (topic, p) in lock(&self.inner.pubs).drain() {
            let _ = xmlrpc::call(uri, "unregisterPublisher", &[s(id), s(&topic), s(api)], t);
            for c in lock(&p.conns).drain(..) {
                let _ = c.shutdown(Shutdown::Both);
            }
        }
        for (topic, sub) in lock(&self.inner.subs).drain() {
            let _ = xmlrpc::call(uri, "unregisterSubscriber", &[s(id), s(&topic), s(api)], t);
            for c in lock(&sub.streams).drain(..) {
                let _ = c.shutdown(Shutdown::Both);
            }
            sub.ready.notify_all();
        }
    }
}

impl Drop for Node {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn ok(v: Value) -> Value {
    Value::Array(vec![Value::Int(1), s(""), v])
}

fn slave_api(inner: &Arc<Inner>, method: &str, p: &[Value]) -> Value {
    match method {
        "getPid" => ok(Value::Int(std::process::id() as i64)),
        "getMasterUri" => ok(s(&inner.opts.master_uri)),
        "getBusInfo" | "getBusStats" => ok(Value::Array(vec![])),
        "getSubscriptions" | "getPublications" => {
            let list: Vec<Value> = if method == "getSubscriptions" {
                lock(&inner.subs)
                    .values()
                    .map(|x| Value::Array(vec![s(&x.topic), s(x.ty)]))
                    .collect()
            } else {
                lock(&inner.pubs)
                    .values()
                    .map(|x| Value::Array(vec![s(&x.topic), s(x.ty)]))
                    .collect()
            };
            ok(Value::Array(list))
        }
        "requestTopic" => {
            let topic = p.get(1).and_then(Value::as_str).unwrap_or("");
            match lock(&inner.pubs).get(&resolve(topic)) {
                Some(pb) => ok(Value::Array(vec![
                    s("TCPROS"),
                    s(&inner.opts.host),
                    Value::Int(pb.port as i64),
                ])),
                None => Value::Array(vec![
                    Value::Int(-1),
                    s(&format!("not a publisher of {topic}")),
                    Value::Array(vec![]),
                ]),
            }
        }
        "publisherUpdate" => {
            let topic = p.get(1).and_then(Value::as_str).unwrap_or("");
            let sub = lock(&inner.subs).get(&resolve(topic)).cloned();
            if let (Some(sub), Some(list)) = (sub, p.get(2)) {
                connect_publishers(inner, &sub, list);
            }
            ok(Value::Int(0))
        }
        "shutdown" => ok(Value::Int(0)),
        "paramUpdate" => ok(Value::Int(0)),
        m => Value::Array(vec![
            Value::Int(-1),
            s(&format!("unknown method {m}")),
            Value::Int(0),
        ]),
    }
}

/// Connects to every publisher URI in `list` not connected yet.
fn connect_publishers(inner: &Arc<Inner>, sub: &Arc<SubShared>, list: &Value) {
    let Some(uris) = list.as_array() else { return };
    for u in uris.iter().filter_map(Value::as_str) {
        if !lock(&sub.connected).insert(u.to_string()) {
            continue;
        }
        let (inner, sub, uri) = (inner.clone(), sub.clone(), u.to_string());
        std::thread::spawn(move || {
            if let Err(e) = subscriber_connection(&inner, &sub, &uri) {
                if !inner.stop.load(Ordering::Relaxed) {
                    eprintln!("ros: {} from {uri}: {e}", sub.topic);
                }
            }
            lock(&sub.connected).remove(&uri);
        });
    }
}

fn subscriber_connection(inner: &Inner, sub: &SubShared, uri: &str) -> Result<(), RosError> {
    let proto = xmlrpc::call(
        uri,
        "requestTopic",
        &[
            s(&inner.caller_id),
            s(&sub.topic),
            Value::Array(vec![Value::Array(vec![s("TCPROS")])]),
        ],
        inner.opts.timeout,
    )?
    .ros_result("requestTopic")?;
    let p = proto.as_array().unwrap_or(&[]);
    let (Some(host), Some(port)) = (
        p.get(1).and_then(Value::as_str),
        p.get(2).and_then(Value::as_int),
    ) else {
        return Err(RosError::XmlRpc {
            peer: uri.into(),
            what: format!("requestTopic answered {proto:?}"),
        });
    };
    let peer = format!("{host}:{port}");
    let io = |e| RosError::Io {
        peer: peer.clone(),
        source: e,
    };
    let mut stream = TcpStream::connect(&peer).map_err(io)?;
    let _ = stream.set_nodelay(true);
    let hdr = encode_header(&[
        ("callerid", &inner.caller_id),
        ("topic", &sub.topic),
        ("md5sum", sub.md5),
        ("type", sub.ty),
        ("message_definition", sub.definition),
        ("tcp_nodelay", "1"),
    ]);
    std::io::Write::write_all(&mut stream, &hdr).map_err(io)?;
    let mut buf = Vec::new();
    read_frame(&mut stream, &mut buf).map_err(io)?;
    let h = decode_header(&buf)?;
    if let Some(e) = field(&h, "error") {
        return Err(RosError::Header(format!("publisher refused: {e}")));
    }
    let theirs = field(&h, "md5sum").unwrap_or("");
    if theirs != sub.md5 && theirs != "*" {
        return Err(RosError::TypeMismatch {
            topic: sub.topic.clone(),
            theirs: format!("{} ({theirs})", field(&h, "type").unwrap_or("?")),
            ours: format!("{} ({})", sub.ty, sub.md5),
        });
    }
    lock(&sub.streams).push(stream.try_clone().map_err(io)?);
    if inner.stop.load(Ordering::Relaxed) {
        return Ok(());
    }
    loop {
        let mut msg = Vec::new();
        match read_frame(&mut stream, &mut msg) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(()),
            Err(e) => return Err(io(e)),
        }
        let mut q = lock(&sub.queue);
        if q.len() >= sub.capacity {
            q.pop_front();
            sub.dropped.fetch_add(1, Ordering::Relaxed);
        }
        q.push_back(msg);
        sub.ready.notify_one();
    }
}

fn accept_subscribers(
    listener: TcpListener,
    sh: Arc<PubShared>,
    stop: Arc<AtomicBool>,
    caller: String,
) {
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let (sh, caller) = (sh.clone(), caller.clone());
                std::thread::spawn(move || {
                    let _ = handshake(stream, &sh, &caller);
                });
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn handshake(mut stream: TcpStream, sh: &PubShared, caller: &str) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(Duration::from_secs(2)))?;
    let mut len = [0u8; 4];
    stream.read_exact(&mut len)?;
    let n = u32::from_le_bytes(len) as usize;
    if n > 1 << 20 {
        return Ok(());
    }
    let mut body = vec![0u8; n];
    stream.read_exact(&mut body)?;
    let Ok(h) = decode_header(&body) else {
        return Ok(());
    };
    let md5 = field(&h, "md5sum").unwrap_or("");
    if md5 != sh.md5 && md5 != "*" {
        let e = format!("topic {} is {} ({}), not {md5}", sh.topic, sh.ty, sh.md5);
        let hdr = encode_header(&[("error", &e)]);
        std::io::Write::write_all(&mut stream, &hdr)?;
        return Ok(());
    }
    let hdr = encode_header(&[
        ("callerid", caller),
        ("topic", &sh.topic),
        ("md5sum", sh.md5),
        ("type", sh.ty),
        ("message_definition", sh.definition),
        ("latching", if sh.latch { "1" } else { "0" }),
    ]);
    std::io::Write::write_all(&mut stream, &hdr)?;
    stream.set_write_timeout(Some(Duration::from_secs(1)))?;
    let _ = stream.set_nodelay(true);
    let mut conns = lock(&sh.conns);
    if let Some(last) = lock(&sh.last).as_ref() {
        write_frame(&mut stream, last)?;
    }
    conns.push(stream);
    Ok(())
}

impl<T: RosMessage> Publisher<T> {
    /// Sends `msg` to every connected subscriber (a subscriber whose socket
    /// fails or stalls for 1 s is dropped).
    pub fn publish(&mut self, msg: &T) {
        self.buf.clear();
        msg.encode(&mut self.buf);
        let mut conns = lock(&self.shared.conns);
        let buf = &self.buf;
        conns.retain_mut(|c| write_frame(c, buf).is_ok());
        if self.shared.latch {
            *lock(&self.shared.last) = Some(self.buf.clone());
        }
    }
    /// Number of connected subscribers.
    pub fn subscribers(&self) -> usize {
        lock(&self.shared.conns).len()
    }
    pub fn topic(&self) -> &str {
        &self.shared.topic
    }
}

impl<T: RosMessage> Subscriber<T> {
    /// The next message, waiting up to `timeout`; `None` on timeout. A
    /// message that does not decode is returned as an error (and consumed).
    pub fn recv_timeout(&self, timeout: Duration) -> Option<Result<T, RosError>> {
        let q = lock(&self.shared.queue);
        let (mut q, _) = self
            .shared
            .ready
            .wait_timeout_while(q, timeout, |q| q.is_empty())
            .unwrap_or_else(|p| p.into_inner());
        q.pop_front().map(|b| T::from_bytes(&b))
    }
    /// The next message if one is waiting.
    pub fn try_recv(&self) -> Option<Result<T, RosError>> {
        lock(&self.shared.queue)
            .pop_front()
            .map(|b| T::from_bytes(&b))
    }
    /// Messages dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }
    /// Number of publishers we are connected to.
    pub fn publishers(&self) -> usize {
        lock(&self.shared.streams).len()
    }
    pub fn topic(&self) -> &str {
        &self.shared.topic
    }
}
