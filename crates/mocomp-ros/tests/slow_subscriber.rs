//! A subscriber that stops reading cannot delay the publisher or the other
//! subscribers: B-scan-sized messages (1 MB, the OCT's rate) to a healthy
//! subscriber and to one that shook hands and never reads again. Against a
//! real master; without ROS this test fails unless `MOCOMP_SKIP_ROS=1`.

use mocomp_ros::msg::{Image, RosMessage};
use mocomp_ros::stats::kind;
use mocomp_ros::tcpros::{decode_header, encode_header, field, read_frame};
use mocomp_ros::testing::master;
use mocomp_ros::xmlrpc::{self, s, Value};
use mocomp_ros::{Node, NodeOptions};
use std::io::Write;
use std::net::TcpStream;
use std::time::{Duration, Instant};

#[test]
fn a_stalled_subscriber_drops_its_own_messages_and_delays_nobody() {
    let Some(m) = master() else { return };
    let a = Node::new(NodeOptions::new(&m.uri, "/oct")).unwrap();
    let b = Node::new(NodeOptions::new(&m.uri, "/healthy")).unwrap();
    let mut publ = a
        .advertise_queued::<Image>("/oct_b_scan", false, 4)
        .unwrap();
    let sub = b.subscribe::<Image>("/oct_b_scan", 1000).unwrap();
    // The stalled one: handshake, then never a read.
    let v = xmlrpc::call(
        a.uri(),
        "requestTopic",
        &[
            s("/stalled"),
            s("/oct_b_scan"),
            Value::Array(vec![Value::Array(vec![s("TCPROS")])]),
        ],
        Duration::from_secs(2),
    )
    .unwrap()
    .ros_result("requestTopic")
    .unwrap();
    let port = v.as_array().unwrap()[2].as_int().unwrap() as u16;
    let mut stalled = TcpStream::connect(("127.0.0.1", port)).unwrap();
    stalled
        .write_all(&encode_header(&[
            ("callerid", "/stalled"),
            ("topic", "/oct_b_scan"),
            ("md5sum", Image::MD5),
            ("type", Image::TYPE),
        ]))
        .unwrap();
    let mut hdr = Vec::new();
    read_frame(&mut stalled, &mut hdr, 1 << 20).unwrap();
    assert!(field(&decode_header(&hdr).unwrap(), "error").is_none());
    let t0 = Instant::now();
    while publ.subscribers() < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "subscribers did not connect"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // 4 s of B-scans at 50 per second.
    let mut publish_ms = Vec::new();
    let n = 200;
    for i in 0..n {
        let img = Image::mono8(
            i,
            1.0 + i as f64 * 0.02,
            "oct",
            1000,
            1024,
            vec![i as u8; 1024 * 1000],
        );
        let t = Instant::now();
        publ.publish(&img);
        publish_ms.push(t.elapsed().as_secs_f64() * 1000.0);
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut got = 0;
    while let Some(r) = sub.recv_timeout(Duration::from_secs(1)) {
        r.unwrap();
        got += 1;
        if got == n {
            break;
        }
    }
    publish_ms.sort_by(|x, y| x.total_cmp(y));
    let worst = publish_ms[publish_ms.len() - 1];
    let p99 = publish_ms[(publish_ms.len() - 1) * 99 / 100];
    let dropped = publ.dropped();
    eprintln!(
        "publish with a stalled subscriber: p99 {p99:.2} ms, max {worst:.2} ms; healthy got {got} of {n}; dropped for the stalled one {dropped}; still connected {}",
        publ.subscribers()
    );
    assert_eq!(got, n, "the healthy subscriber lost messages");
    // A copy into each queue: far below the B-scan period (the old
    // publisher wrote to each socket in turn, up to 1 s for a stalled one).
    assert!(worst < 20.0, "publish took {worst:.1} ms");
    assert!(
        dropped > 0,
        "nothing dropped for a subscriber that never reads"
    );
    assert!(a.stats().count(kind::SLOW_SUBSCRIBER) > 0);
    // The stalled one is disconnected once a write has made no progress
    // for the write timeout.
    let t0 = Instant::now();
    while publ.subscribers() > 1 && t0.elapsed() < Duration::from_secs(10) {
        publ.publish(&Image::default());
        std::thread::sleep(Duration::from_millis(100));
    }
    eprintln!(
        "stalled subscriber disconnected after a further {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(
        publ.subscribers(),
        1,
        "the stalled subscriber is still connected"
    );
    drop(stalled);
}
