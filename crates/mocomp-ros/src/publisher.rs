//! TCPROS publishers. Each subscriber connection has its own bounded queue
//! and writer thread: `publish` copies the message into every queue and
//! returns, so a stalled subscriber (rqt, rosbag, a dead peer) drops its
//! own oldest messages (counted) and never delays the caller. Buffers
//! circulate between the queue and the writer: no allocation per message
//! once the queues are warm.

use crate::msg::RosMessage;
use crate::stats::{kind, NetStats};
use crate::tcpros::{decode_header, encode_header, field, write_frame, MAX_HEADER_BYTES};
use std::collections::VecDeque;
use std::io::Read;
use std::marker::PhantomData;
use std::net::{Shutdown, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// A subscriber that takes no frame for this long is disconnected.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(2);

pub(crate) fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Messages waiting for one subscriber, and spare buffers.
struct Ring {
    queued: VecDeque<Vec<u8>>,
    spare: Vec<Vec<u8>>,
}

/// One subscriber's connection.
pub(crate) struct Outgoing {
    pub(crate) id: u64,
    pub(crate) peer: String,
    stream: TcpStream,
    capacity: usize,
    ring: Mutex<Ring>,
    ready: Condvar,
    pub(crate) closed: AtomicBool,
}

impl Outgoing {
    /// Queues a copy of `frame`; the oldest queued message makes room when
    /// full. Returns whether one was dropped.
    fn push(&self, frame: &[u8]) -> bool {
        let mut r = lock(&self.ring);
        let mut dropped = false;
        let mut buf = if r.queued.len() >= self.capacity {
            dropped = true;
            r.queued.pop_front().unwrap_or_default()
        } else {
            r.spare.pop().unwrap_or_default()
        };
        buf.clear();
        buf.extend_from_slice(frame);
        r.queued.push_back(buf);
        self.ready.notify_one();
        dropped
    }

    /// The panic path: like [`Self::push`] but never waits for a lock and
    /// allocates nothing (it reuses the oldest queued buffer if no spare).
    fn push_now(&self, frame: &[u8]) {
        let Ok(mut r) = self.ring.try_lock() else {
            return;
        };
        let buf = match r.spare.pop() {
            Some(b) => Some(b),
            None => r.queued.pop_front(),
        };
        if let Some(mut b) = buf {
            b.clear();
            if b.capacity() >= frame.len() {
                b.extend_from_slice(frame);
                r.queued.push_back(b);
            }
        }
        self.ready.notify_one();
    }

    fn close(&self) {
        self.closed.store(true, Ordering::SeqCst);
        let _ = self.stream.shutdown(Shutdown::Both);
        self.ready.notify_all();
    }

    /// The writer thread: takes queued frames and writes them.
    fn write_loop(&self, stop: &AtomicBool) {
        let mut w = match self.stream.try_clone() {
            Ok(w) => w,
            Err(_) => return self.close(),
        };
        loop {
            let frame = {
                let mut r = lock(&self.ring);
                loop {
                    if self.closed.load(Ordering::SeqCst) || stop.load(Ordering::Relaxed) {
                        drop(r);
                        return self.close();
                    }
                    if let Some(f) = r.queued.pop_front() {
                        break f;
                    }
                    r = self
                        .ready
                        .wait_timeout(r, Duration::from_millis(200))
                        .map(|(g, _)| g)
                        .unwrap_or_else(|p| p.into_inner().0);
                }
            };
            let ok = write_frame(&mut w, &frame).is_ok();
            lock(&self.ring).spare.push(frame);
            if !ok {
                return self.close();
            }
        }
    }
}

pub(crate) struct PubShared {
    pub(crate) topic: String,
    pub(crate) ty: &'static str,
    pub(crate) md5: &'static str,
    definition: &'static str,
    pub(crate) port: u16,
    latch: bool,
    queue_len: usize,
    pub(crate) conns: Mutex<Vec<Arc<Outgoing>>>,
    /// The latched message (empty: none yet).
    last: Mutex<Vec<u8>>,
    stats: Arc<NetStats>,
    dropped: AtomicU64,
}

/// Publishes messages of type `T` on one topic.
pub struct Publisher<T: RosMessage> {
    pub(crate) shared: Arc<PubShared>,
    buf: Vec<u8>,
    _t: PhantomData<T>,
}

/// Starts accepting subscribers of `topic` on `listener`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn start<T: RosMessage>(
    listener: TcpListener,
    topic: String,
    latch: bool,
    queue_len: usize,
    stop: Arc<AtomicBool>,
    caller: String,
    stats: Arc<NetStats>,
    ids: Arc<AtomicU64>,
) -> std::io::Result<Publisher<T>> {
    let port = listener.local_addr()?.port();
    listener.set_nonblocking(true)?;
    let shared = Arc::new(PubShared {
        topic,
        ty: T::TYPE,
        md5: T::MD5,
        definition: T::DEFINITION,
        port,
        latch,
        queue_len: queue_len.max(1),
        conns: Mutex::new(Vec::new()),
        last: Mutex::new(Vec::new()),
        stats,
        dropped: AtomicU64::new(0),
    });
    let sh = shared.clone();
    std::thread::Builder::new()
        .name("ros-pub-accept".into())
        .spawn(move || accept_subscribers(listener, sh, stop, caller, ids))?;
    Ok(Publisher {
        shared,
        buf: Vec::new(),
        _t: PhantomData,
    })
}

fn accept_subscribers(
    listener: TcpListener,
    sh: Arc<PubShared>,
    stop: Arc<AtomicBool>,
    caller: String,
    ids: Arc<AtomicU64>,
) {
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                let (sh, caller, stop) = (sh.clone(), caller.clone(), stop.clone());
                let id = ids.fetch_add(1, Ordering::Relaxed);
                let _ = std::thread::Builder::new()
                    .name("ros-pub-conn".into())
                    .spawn(move || {
                        if let Some(c) = handshake(stream, &sh, &caller, id, peer.to_string()) {
                            c.write_loop(&stop);
                        }
                    });
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    for c in lock(&sh.conns).drain(..) {
        c.close();
    }
}

/// The TCPROS handshake with a new subscriber; its connection, queued with
/// the latched message, once accepted.
fn handshake(
    mut stream: TcpStream,
    sh: &PubShared,
    caller: &str,
    id: u64,
    peer: String,
) -> Option<Arc<Outgoing>> {
    stream.set_nonblocking(false).ok()?;
    stream.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    let mut len = [0u8; 4];
    if let Err(e) = stream.read_exact(&mut len) {
        sh.stats
            .bad(kind::TCPROS_HEADER, &format!("from {peer}: {e}"));
        return None;
    }
    let n = u32::from_le_bytes(len) as usize;
    if n > MAX_HEADER_BYTES {
        sh.stats.bad(
            kind::TCPROS_HEADER,
            &format!("from {peer}: {n} bytes, over {MAX_HEADER_BYTES}"),
        );
        return None;
    }
    let mut body = vec![0u8; n];
    if let Err(e) = stream.read_exact(&mut body) {
        sh.stats
            .bad(kind::TCPROS_HEADER, &format!("from {peer}: {e}"));
        return None;
    }
    let h = match decode_header(&body) {
        Ok(h) => h,
        Err(e) => {
            sh.stats
                .bad(kind::TCPROS_HEADER, &format!("from {peer}: {e}"));
            return None;
        }
    };
    let md5 = field(&h, "md5sum").unwrap_or("");
    if md5 != sh.md5 && md5 != "*" {
        let e = format!("topic {} is {} ({}), not {md5}", sh.topic, sh.ty, sh.md5);
        let _ = std::io::Write::write_all(&mut stream, &encode_header(&[("error", &e)]));
        return None;
    }
    let hdr = encode_header(&[
        ("callerid", caller),
        ("topic", &sh.topic),
        ("md5sum", sh.md5),
        ("type", sh.ty),
        ("message_definition", sh.definition),
        ("latching", if sh.latch { "1" } else { "0" }),
    ]);
    std::io::Write::write_all(&mut stream, &hdr).ok()?;
    stream.set_write_timeout(Some(WRITE_TIMEOUT)).ok()?;
    let _ = stream.set_nodelay(true);
    let peer = field(&h, "callerid").map_or(peer, |c| c.to_string());
    let c = Arc::new(Outgoing {
        id,
        peer,
        stream,
        capacity: sh.queue_len,
        ring: Mutex::new(Ring {
            queued: VecDeque::with_capacity(sh.queue_len + 1),
            spare: Vec::new(),
        }),
        ready: Condvar::new(),
        closed: AtomicBool::new(false),
    });
    // The latched message first, under the connections' lock so that no
    // newer message can overtake it.
    let mut conns = lock(&sh.conns);
    let last = lock(&sh.last);
    if !last.is_empty() {
        c.push(&last);
    }
    drop(last);
    conns.push(c.clone());
    Some(c)
}

impl<T: RosMessage> Publisher<T> {
    /// Queues `msg` for every connected subscriber and returns at once (a
    /// subscriber whose queue is full loses its oldest message; one that
    /// takes nothing for [`WRITE_TIMEOUT`] is disconnected).
    pub fn publish(&mut self, msg: &T) {
        self.buf.clear();
        msg.encode(&mut self.buf);
        let sh = &self.shared;
        let mut conns = lock(&sh.conns);
        conns.retain(|c| !c.closed.load(Ordering::SeqCst));
        for c in conns.iter() {
            if c.push(&self.buf) {
                sh.dropped.fetch_add(1, Ordering::Relaxed);
                sh.stats.bad(
                    kind::SLOW_SUBSCRIBER,
                    &format!("{} on {}", c.peer, sh.topic),
                );
            }
        }
        if sh.latch {
            let mut last = lock(&sh.last);
            last.clear();
            last.extend_from_slice(&self.buf);
        }
    }

    /// Number of connected subscribers.
    pub fn subscribers(&self) -> usize {
        lock(&self.shared.conns)
            .iter()
            .filter(|c| !c.closed.load(Ordering::SeqCst))
            .count()
    }

    /// Messages dropped for slow subscribers on this topic.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    pub fn topic(&self) -> &str {
        &self.shared.topic
    }

    /// A handle that can queue `msg` for every subscriber from a panic
    /// hook: pre-encoded now, sent later without allocating or waiting on
    /// a lock.
    pub fn emergency(&self, msg: &T) -> EmergencyMessage {
        EmergencyMessage {
            shared: self.shared.clone(),
            frame: msg.to_bytes(),
        }
    }
}

/// A message pre-encoded for the panic path ([`Publisher::emergency`]).
pub struct EmergencyMessage {
    shared: Arc<PubShared>,
    frame: Vec<u8>,
}

impl EmergencyMessage {
    /// Queues the message for every subscriber whose locks are free, and
    /// waits up to `wait` for the writers to send it. Allocation-free.
    pub fn send(&self, wait: Duration) {
        let Ok(conns) = self.shared.conns.try_lock() else {
            return;
        };
        for c in conns.iter() {
            c.push_now(&self.frame);
        }
        drop(conns);
        std::thread::sleep(wait);
    }
}
