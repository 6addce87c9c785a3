//! A ROS 1 node: registration with the master, the slave API (so the master
//! and other nodes can reach us, and `rosnode info`, `ping` and `kill`
//! work), the parameter server, TCPROS publishers ([`crate::publisher`])
//! and subscribers. Each connection runs on its own thread; subscribers
//! hand raw messages to the caller through a bounded queue (oldest dropped
//! and counted when full). Every length a peer declares is checked against
//! a cap before anything is allocated; bad input is counted in
//! [`NetStats`] and logged, never fatal.

use crate::msg::RosMessage;
use crate::names::Names;
use crate::publisher::{lock, PubShared};
use crate::stats::{kind, NetStats};
use crate::tcpros::{decode_header, encode_header, field, read_frame, FrameError};
use crate::xmlrpc::{self, s, Value};
use crate::{Publisher, RosError};
use std::collections::{HashMap, HashSet, VecDeque};
use std::marker::PhantomData;
use std::net::{Shutdown, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// How to reach the master and how others reach us.
#[derive(Debug, Clone)]
pub struct NodeOptions {
    /// `ROS_MASTER_URI`, e.g. `http://localhost:11311/`.
    pub master_uri: String,
    /// The node's name, namespace and remappings.
    pub names: Names,
    /// Host name or IP other nodes use to reach us (`ROS_IP`/`ROS_HOSTNAME`).
    pub host: String,
    /// Timeout of each XML-RPC call and connection attempt.
    pub timeout: Duration,
}

impl NodeOptions {
    /// Options for a node named `name` (at the root, no remappings) talking
    /// to the master at `master_uri`, reachable on loopback.
    pub fn new(master_uri: &str, name: &str) -> Self {
        NodeOptions {
            master_uri: master_uri.to_string(),
            names: Names::plain(name),
            host: "127.0.0.1".into(),
            timeout: Duration::from_secs(2),
        }
    }
}

/// The address other hosts reach this node at, as rospy chooses it:
/// `__ip`/`__hostname`, `ROS_IP`, `ROS_HOSTNAME`, else the machine's host
/// name (when it resolves), else loopback.
pub fn default_host(arg: Option<&str>) -> String {
    let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    if let Some(h) = arg
        .map(str::to_string)
        .or_else(|| env("ROS_IP"))
        .or_else(|| env("ROS_HOSTNAME"))
    {
        return h;
    }
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .map(|h| h.trim().to_string())
        .unwrap_or_default();
    if !name.is_empty()
        && (name.as_str(), 0u16)
            .to_socket_addrs()
            .is_ok_and(|mut a| a.next().is_some())
    {
        name
    } else {
        "127.0.0.1".into()
    }
}

/// Resolves a topic name to a global one at the root (`oct_b_scan` ->
/// `/oct_b_scan`); a node resolves with its own [`Names`].
pub fn resolve(name: &str) -> String {
    Names::plain("x").resolve(name)
}

struct SubShared {
    topic: String,
    ty: &'static str,
    md5: &'static str,
    definition: &'static str,
    capacity: usize,
    /// Largest frame accepted.
    max_bytes: usize,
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
    /// Why the slave API was asked to shut the node down (`rosnode kill`,
    /// or a new node of the same name).
    kill: Mutex<Option<String>>,
    pubs: Mutex<HashMap<String, Arc<PubShared>>>,
    subs: Mutex<HashMap<String, Arc<SubShared>>>,
    stats: Arc<NetStats>,
    /// Connection ids for `getBusInfo`.
    ids: Arc<AtomicU64>,
}

/// A ROS 1 node. Dropping it unregisters from the master and closes every
/// connection.
pub struct Node {
    inner: Arc<Inner>,
}

/// Receives messages of type `T` from one topic.
pub struct Subscriber<T: RosMessage> {
    shared: Arc<SubShared>,
    _t: PhantomData<T>,
}

impl Node {
    /// Starts the slave API and checks that the master answers.
    pub fn new(opts: NodeOptions) -> Result<Node, RosError> {
        let name = opts.names.node().to_string();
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
            kill: Mutex::new(None),
            pubs: Mutex::new(HashMap::new()),
            subs: Mutex::new(HashMap::new()),
            stats: Arc::new(NetStats::default()),
            ids: Arc::new(AtomicU64::new(1)),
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
        let (stop, stats) = (inner.stop.clone(), inner.stats.clone());
        std::thread::Builder::new()
            .name("ros-slave-api".into())
            .spawn(move || xmlrpc::serve(listener, handler, stop, stats))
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

    /// The node's slave API URI.
    pub fn uri(&self) -> &str {
        &self.inner.caller_api
    }

    /// `name` resolved as this node resolves it (namespace, `~`, remaps).
    pub fn resolve(&self, name: &str) -> String {
        self.inner.opts.names.resolve(name)
    }

    /// Bad input from the network so far.
    pub fn stats(&self) -> &NetStats {
        &self.inner.stats
    }

    /// Why the node was asked to shut down over its slave API, if it was
    /// (`rosnode kill`, or another node taking its name).
    pub fn shutdown_requested(&self) -> Option<String> {
        lock(&self.inner.kill).clone()
    }

    /// A parameter (`name` resolved like a topic: `~x` is private); `None`
    /// when it is not set.
    pub fn get_param(&self, name: &str) -> Result<Option<Value>, RosError> {
        let key = self.resolve(name);
        let key = match key.trim_end_matches('/') {
            "" => "/",
            k => k,
        };
        let reply = xmlrpc::call(
            &self.inner.opts.master_uri,
            "getParam",
            &[s(&self.inner.caller_id), s(key)],
            self.inner.opts.timeout,
        )?;
        let code = reply
            .as_array()
            .and_then(|a| a.first())
            .and_then(Value::as_int);
        if code == Some(-1) {
            return Ok(None);
        }
        reply.ros_result("getParam").map(Some)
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

    /// Advertises `topic` (resolved by the node's names). With `latch`,
    /// late subscribers get the last message. Each subscriber gets a queue
    /// of 16 messages.
    pub fn advertise<T: RosMessage>(
        &self,
        topic: &str,
        latch: bool,
    ) -> Result<Publisher<T>, RosError> {
        self.advertise_queued(topic, latch, 16)
    }

    /// [`Self::advertise`] with `queue_len` messages per subscriber.
    pub fn advertise_queued<T: RosMessage>(
        &self,
        topic: &str,
        latch: bool,
        queue_len: usize,
    ) -> Result<Publisher<T>, RosError> {
        let topic = self.resolve(topic);
        let io = |e| RosError::Io {
            peer: format!("publisher listener for {topic}"),
            source: e,
        };
        let listener = TcpListener::bind("0.0.0.0:0").map_err(io)?;
        let p = crate::publisher::start::<T>(
            listener,
            topic.clone(),
            latch,
            queue_len,
            self.inner.stop.clone(),
            self.inner.caller_id.clone(),
            self.inner.stats.clone(),
            self.inner.ids.clone(),
        )
        .map_err(io)?;
        lock(&self.inner.pubs).insert(topic.clone(), p.shared.clone());
        self.master(
            "registerPublisher",
            &[
                s(&self.inner.caller_id),
                s(&topic),
                s(T::TYPE),
                s(&self.inner.caller_api),
            ],
        )?;
        Ok(p)
    }

    /// Subscribes to `topic`, keeping at most `capacity` unread messages.
    /// Frames over the type's [`RosMessage::MAX_BYTES`] close the
    /// connection (counted).
    pub fn subscribe<T: RosMessage>(
        &self,
        topic: &str,
        capacity: usize,
    ) -> Result<Subscriber<T>, RosError> {
        self.subscribe_capped(topic, capacity, T::MAX_BYTES)
    }

    /// [`Self::subscribe`] accepting frames of at most `max_bytes`.
    pub fn subscribe_capped<T: RosMessage>(
        &self,
        topic: &str,
        capacity: usize,
        max_bytes: usize,
    ) -> Result<Subscriber<T>, RosError> {
        let topic = self.resolve(topic);
        let shared = Arc::new(SubShared {
            topic: topic.clone(),
            ty: T::TYPE,
            md5: T::MD5,
            definition: T::DEFINITION,
            capacity: capacity.max(1),
            max_bytes,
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
                c.closed.store(true, Ordering::SeqCst);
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
        "getBusInfo" => ok(bus_info(inner)),
        "getBusStats" => ok(Value::Array(vec![
            Value::Array(vec![]),
            Value::Array(vec![]),
            Value::Array(vec![]),
        ])),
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
        "shutdown" => {
            let why = p.get(1).and_then(Value::as_str).unwrap_or("").to_string();
            let by = p.first().and_then(Value::as_str).unwrap_or("?");
            log::warn!("asked to shut down by {by} over the slave API: {why}");
            *lock(&inner.kill) = Some(if why.is_empty() {
                format!("shutdown by {by}")
            } else {
                why
            });
            ok(Value::Int(0))
        }
        "paramUpdate" => ok(Value::Int(0)),
        m => Value::Array(vec![
            Value::Int(-1),
            s(&format!("unknown method {m}")),
            Value::Int(0),
        ]),
    }
}

/// `getBusInfo`: one entry per connection, `[id, peer, direction,
/// transport, topic, connected]`.
fn bus_info(inner: &Inner) -> Value {
    let mut out = Vec::new();
    for p in lock(&inner.pubs).values() {
        for c in lock(&p.conns).iter() {
            out.push(Value::Array(vec![
                Value::Int(c.id as i64),
                s(&c.peer),
                s("o"),
                s("TCPROS"),
                s(&p.topic),
                Value::Bool(!c.closed.load(Ordering::SeqCst)),
            ]));
        }
    }
    for sub in lock(&inner.subs).values() {
        for (i, u) in lock(&sub.connected).iter().enumerate() {
            out.push(Value::Array(vec![
                Value::Int(i as i64),
                s(u),
                s("i"),
                s("TCPROS"),
                s(&sub.topic),
                Value::Bool(true),
            ]));
        }
    }
    Value::Array(out)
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
                    log::warn!("{} from {uri}: {e}", sub.topic);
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
    let addr = peer
        .to_socket_addrs()
        .map_err(io)?
        .next()
        .ok_or_else(|| RosError::BadUri(peer.clone()))?;
    let mut stream = TcpStream::connect_timeout(&addr, inner.opts.timeout).map_err(io)?;
    let _ = stream.set_nodelay(true);
    // The handshake within the timeout; then messages come when they come
    // (a latched or rare topic is silent for long).
    stream
        .set_read_timeout(Some(inner.opts.timeout))
        .map_err(io)?;
    stream
        .set_write_timeout(Some(inner.opts.timeout))
        .map_err(io)?;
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
    if let Err(e) = read_frame(&mut stream, &mut buf, crate::tcpros::MAX_HEADER_BYTES) {
        inner
            .stats
            .bad(kind::TCPROS_HEADER, &format!("from {peer}: {e}"));
        return Ok(());
    }
    let h = match decode_header(&buf) {
        Ok(h) => h,
        Err(e) => {
            inner
                .stats
                .bad(kind::TCPROS_HEADER, &format!("from {peer}: {e}"));
            return Ok(());
        }
    };
    stream.set_read_timeout(None).map_err(io)?;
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
        match read_frame(&mut stream, &mut msg, sub.max_bytes) {
            Ok(()) => {}
            Err(FrameError::Closed) => return Ok(()),
            Err(e @ FrameError::Oversized { .. }) => {
                inner.stats.bad(
                    kind::TCPROS_OVERSIZED,
                    &format!("{} from {peer}: {e}", sub.topic),
                );
                return Ok(());
            }
            Err(e @ FrameError::Truncated { .. }) => {
                if !inner.stop.load(Ordering::Relaxed) {
                    inner.stats.bad(
                        kind::TCPROS_TRUNCATED,
                        &format!("{} from {peer}: {e}", sub.topic),
                    );
                }
                return Ok(());
            }
            Err(FrameError::Io(e)) => return Err(io(e)),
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
