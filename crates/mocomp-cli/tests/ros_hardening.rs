//! The node under hostile input over a real master, while it compensates:
//! an HTTP request declaring a 10 TB body to its slave API, an image frame
//! over the configured B-scan's size, a frame cut short by a publisher
//! that hangs up, and a subscriber of its commands that never reads. The
//! node keeps running and commanding at its period, counts and logs every
//! bad input, and a second node taking its name stops it with zero
//! velocity. Without ROS this test fails unless `MOCOMP_SKIP_ROS=1`.

mod common;

use common::{json, sigterm, spawn, tmp, wait_for, Proc};
use mocomp_ros::msg::{Image, RosMessage, Vector3};
use mocomp_ros::tcpros::{decode_header, encode_header, field, read_frame};
use mocomp_ros::testing::master;
use mocomp_ros::xmlrpc::{self, s, Value};
use mocomp_ros::{NetStats, Node, NodeOptions};
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * p).round() as usize]
}

const CONFIG: &str = r#"
name = "hardening"
seed = 3
duration_s = 60.0
[motion]
kind = "sinusoid"
amplitude_um = 100.0
period_s = 5.0
phase_rad = 0.0
random_phase = true
[task]
kind = "hold_distance"
start_height_um = [100.0, 400.0]
warmup_s = 1.5
engage = "at_turning_point"
[controller]
kind = "predictive"
engage_quiet_s = 0.0
engage_settled_scans = 0
[segmenter]
kind = "classical"
[twin.robot]
latency_s = 0.005
"#;

/// The node's slave API URI, from the master.
fn lookup(uri: &str, name: &str) -> String {
    let v = xmlrpc::call(
        uri,
        "lookupNode",
        &[s("/probe"), s(name)],
        Duration::from_secs(2),
    )
    .unwrap()
    .ros_result("lookupNode")
    .unwrap();
    v.as_str().unwrap().to_string()
}

/// A TCPROS connection to `topic`'s publisher at `node_uri`, handshake done.
fn connect_raw(node_uri: &str, topic: &str, md5: &str, ty: &str) -> TcpStream {
    let v = xmlrpc::call(
        node_uri,
        "requestTopic",
        &[
            s("/stalled"),
            s(topic),
            Value::Array(vec![Value::Array(vec![s("TCPROS")])]),
        ],
        Duration::from_secs(2),
    )
    .unwrap()
    .ros_result("requestTopic")
    .unwrap();
    let p = v.as_array().unwrap();
    let port = p[2].as_int().unwrap();
    let mut c = TcpStream::connect(("127.0.0.1", port as u16)).unwrap();
    c.write_all(&encode_header(&[
        ("callerid", "/stalled"),
        ("topic", topic),
        ("md5sum", md5),
        ("type", ty),
    ]))
    .unwrap();
    let mut buf = Vec::new();
    read_frame(&mut c, &mut buf, 1 << 20).unwrap();
    assert!(field(&decode_header(&buf).unwrap(), "error").is_none());
    c
}

/// A publisher of `topic` that is only an XML-RPC answer and a socket: it
/// shakes hands, sends `frame_len` declared bytes but only `sent` of them,
/// and hangs up.
fn truncating_publisher(uri: &str, topic: &str, frame_len: u32, sent: usize) {
    let tcp = TcpListener::bind("127.0.0.1:0").unwrap();
    let tcp_port = tcp.local_addr().unwrap().port();
    let api = TcpListener::bind("127.0.0.1:0").unwrap();
    let api_uri = format!("http://127.0.0.1:{}/", api.local_addr().unwrap().port());
    let handler: Arc<xmlrpc::Handler> = Arc::new(move |m: &str, _p: &[Value]| match m {
        "requestTopic" => Value::Array(vec![
            Value::Int(1),
            s(""),
            Value::Array(vec![
                s("TCPROS"),
                s("127.0.0.1"),
                Value::Int(tcp_port as i64),
            ]),
        ]),
        _ => Value::Array(vec![Value::Int(1), s(""), Value::Int(0)]),
    });
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    std::thread::spawn(move || xmlrpc::serve(api, handler, st, Arc::new(NetStats::default())));
    let t = topic.to_string();
    let served = std::thread::spawn(move || {
        let (mut c, _) = tcp.accept().unwrap();
        let mut len = [0u8; 4];
        c.read_exact(&mut len).unwrap();
        let mut hdr = vec![0u8; u32::from_le_bytes(len) as usize];
        c.read_exact(&mut hdr).unwrap();
        c.write_all(&encode_header(&[
            ("callerid", "/truncating"),
            ("topic", &t),
            ("md5sum", Image::MD5),
            ("type", Image::TYPE),
        ]))
        .unwrap();
        c.write_all(&frame_len.to_le_bytes()).unwrap();
        c.write_all(&vec![7u8; sent]).unwrap();
        std::thread::sleep(Duration::from_millis(100));
    });
    xmlrpc::call(
        uri,
        "registerPublisher",
        &[s("/truncating"), s(topic), s(Image::TYPE), s(&api_uri)],
        Duration::from_secs(2),
    )
    .unwrap()
    .ros_result("registerPublisher")
    .unwrap();
    served.join().unwrap();
    let _ = xmlrpc::call(
        uri,
        "unregisterPublisher",
        &[s("/truncating"), s(topic), s(&api_uri)],
        Duration::from_secs(2),
    );
    stop.store(true, Ordering::Relaxed);
}

/// The loop runs in real time: one of these tests at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// The twin-node (its figures to `d/twin.json`) and the node with
/// `node_extra`, on the test's config, their logs in `d`.
fn start_loop(d: &Path, uri: &str, node_extra: &[&str]) -> (Proc, Proc) {
    let cfg = d.join("loop.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let cfg_s = cfg.to_str().unwrap();
    let twin_stats = d.join("twin.json");
    let twin = spawn(
        &[
            "twin-node",
            cfg_s,
            "--command-timeout",
            "0",
            "--stats",
            twin_stats.to_str().unwrap(),
        ],
        uri,
        &d.join("twin.log"),
    );
    let mut args = vec!["node", "--config", cfg_s];
    args.extend_from_slice(node_extra);
    let node = spawn(&args, uri, &d.join("node.log"));
    (twin, node)
}

#[test]
fn a_panic_in_the_node_stops_the_robot() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp("ros_panic");
    let (mut twin, mut node) = start_loop(&d, &uri, &["--panic-after", "8"]);
    wait_for("the node to panic", 40, || {
        node.0.try_wait().ok().flatten().is_some()
    });
    let status = node.0.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    sigterm(&mut twin);
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    assert!(
        !status.success() && log.contains("fault injection"),
        "{status:?}\n{log}"
    );
    let tw = json(&d.join("twin.json"));
    assert!(tw["commands_received"].as_u64().unwrap() > 100, "{tw}");
    assert!(
        tw["driven_s"].as_f64().unwrap_or(0.0) > 1.0,
        "never compensated: {tw}"
    );
    let last = &tw["last_command_mm_per_s"];
    assert_eq!(
        (last[0].as_f64(), last[1].as_f64()),
        (Some(0.0), Some(0.0)),
        "the last command after the panic: {tw}"
    );
}

#[test]
fn hostile_input_never_stops_the_node_or_its_command_period() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp("ros_hardening");
    let node_stats = d.join("node.json");
    let (_twin, mut node) = start_loop(&d, &uri, &["--stats", node_stats.to_str().unwrap()]);
    // A listener of the commands: their arrival times.
    let me = Node::new(NodeOptions::new(&uri, "/listener")).unwrap();
    let cmds = me
        .subscribe::<Vector3>("/eyerobot2/desiredTipVelocities", 100_000)
        .unwrap();
    let arrivals = Arc::new(Mutex::new(Vec::<(f64, Vector3)>::new()));
    let done = Arc::new(AtomicBool::new(false));
    let (arr, dn) = (arrivals.clone(), done.clone());
    let t0 = Instant::now();
    let listener = std::thread::spawn(move || {
        while !dn.load(Ordering::Relaxed) {
            if let Some(Ok(v)) = cmds.recv_timeout(Duration::from_millis(50)) {
                arr.lock().unwrap().push((t0.elapsed().as_secs_f64(), v));
            }
        }
    });
    let nonzero = || {
        arrivals
            .lock()
            .unwrap()
            .iter()
            .filter(|(_, v)| v.z != 0.0)
            .count()
    };
    wait_for("the loop engaged (non-zero commands)", 40, || {
        nonzero() > 50
    });
    let engaged_s = t0.elapsed().as_secs_f64();
    let node_uri = lookup(&uri, "/mocomp");

    // 1. A subscriber of the commands that never reads (a tiny receive
    //    window, so the kernel's buffers fill soon).
    let stalled = connect_raw(
        &node_uri,
        "/eyerobot2/desiredTipVelocities",
        Vector3::MD5,
        Vector3::TYPE,
    );
    // SAFETY: setsockopt on a socket we own, with a valid int.
    unsafe {
        use std::os::fd::AsRawFd;
        let v: libc::c_int = 256;
        libc::setsockopt(
            stalled.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_RCVBUF,
            &v as *const _ as *const libc::c_void,
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
    }

    // 2. A 10 TB request to the slave API: refused, counted.
    let hp = xmlrpc::host_port(&node_uri).unwrap();
    let mut c = TcpStream::connect(&hp).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    c.write_all(b"POST /RPC2 HTTP/1.1\r\nContent-Length: 10000000000000\r\n\r\n<methodCall>")
        .unwrap();
    let mut reply = String::new();
    let _ = c.read_to_string(&mut reply);
    assert!(
        reply.starts_with("HTTP/1.1 413"),
        "reply to a 10 TB request: {reply:?}"
    );
    // An unterminated header line of 1 MB: refused.
    let mut c = TcpStream::connect(&hp).unwrap();
    let _ = c.write_all(&vec![b'a'; 1 << 20]);
    drop(c);

    // 3. An image over the configured B-scan's size (5x the rows).
    let bad = Node::new(NodeOptions::new(&uri, "/big_oct")).unwrap();
    let mut images = bad.advertise::<Image>("oct_b_scan", false).unwrap();
    wait_for("the node subscribing to the big OCT", 20, || {
        images.subscribers() == 1
    });
    images.publish(&Image::mono8(
        1,
        0.0,
        "oct",
        1000,
        5 * 1024,
        vec![0; 5 * 1024 * 1000],
    ));

    // 4. A frame cut short by a publisher that hangs up.
    truncating_publisher(&uri, "/oct_b_scan", 1_000_000, 1000);

    // Compensation goes on for a while with the stalled subscriber attached.
    std::thread::sleep(Duration::from_secs(6));
    let bad_end_s = t0.elapsed().as_secs_f64();

    // 5. A second node of the same name: the master tells the first to shut
    //    down; it stops the robot and ends.
    let usurper = Node::new(NodeOptions::new(&uri, "/mocomp")).unwrap();
    let _p = usurper
        .advertise::<Vector3>("/usurper_topic", false)
        .unwrap();
    wait_for("the node to end after a node took its name", 20, || {
        node.0.try_wait().ok().flatten().is_some()
    });
    let status = node.0.wait().unwrap();
    std::thread::sleep(Duration::from_millis(500));
    done.store(true, Ordering::Relaxed);
    listener.join().unwrap();
    drop(stalled);

    let arrivals = arrivals.lock().unwrap().clone();
    let mut intervals_ms: Vec<f64> = arrivals
        .windows(2)
        .filter(|w| w[0].0 >= engaged_s && w[1].0 <= bad_end_s)
        .map(|w| (w[1].0 - w[0].0) * 1000.0)
        .collect();
    assert!(
        intervals_ms.len() > 200,
        "{} commands while attacked",
        intervals_ms.len()
    );
    let n = intervals_ms.len();
    let p50 = percentile(&mut intervals_ms, 0.5);
    let p99 = percentile(&mut intervals_ms, 0.99);
    let worst = percentile(&mut intervals_ms, 1.0);
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    eprintln!(
        "command intervals under attack ({n}): p50 {p50:.1} ms, p99 {p99:.1} ms, max {worst:.1} ms"
    );
    assert!(
        status.success(),
        "the node did not end cleanly: {status:?}\n{log}"
    );
    // The command period (10 ms) holds: a stall of the old publisher held
    // commands for up to 1 s.
    assert!(p99 < 50.0, "p99 command interval {p99:.1} ms\n{log}");
    let last = arrivals.last().unwrap().1;
    assert_eq!((last.x, last.z), (0.0, 0.0), "last command not zero");
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&node_stats).unwrap()).unwrap();
    let net = &st["network"];
    for k in [
        "oversized HTTP message",
        "oversized TCPROS frame",
        "truncated TCPROS frame",
    ] {
        assert!(
            net[k].as_u64().unwrap_or(0) >= 1,
            "{k} not counted: {st}\n{log}"
        );
    }
    for k in [
        "oversized HTTP message",
        "oversized TCPROS frame",
        "truncated TCPROS frame",
    ] {
        assert!(log.contains(k), "{k} not logged:\n{log}");
    }
    assert!(log.contains("shut down over ROS"), "{log}");
}
