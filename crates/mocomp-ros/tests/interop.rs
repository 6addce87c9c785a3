//! Against a real ROS master (Debian's `rosmaster`, as `.ci/run` installs
//! it) and real ROS tools (`rostopic`, Python rospy): our publisher and
//! subscriber talk to each other and to clients we did not write.
//! Without ROS installed these tests fail unless `MOCOMP_SKIP_ROS=1`.

use mocomp_ros::msg::{Header, Image, RosString, Time, Vector3};
use mocomp_ros::testing::{free_port, master};
use mocomp_ros::{Node, NodeOptions, RosError};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn wait_until(mut f: impl FnMut() -> bool, secs: u64) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(secs) {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

#[test]
fn our_publisher_and_subscriber_talk_through_a_real_master() {
    let Some(m) = master() else { return };
    let a = Node::new(NodeOptions::new(&m.uri, "pub_node")).unwrap();
    let b = Node::new(NodeOptions::new(&m.uri, "sub_node")).unwrap();
    // Subscriber first: it learns of the publisher through publisherUpdate.
    let sub = b.subscribe::<Image>("oct_b_scan", 16).unwrap();
    let mut publ = a.advertise::<Image>("oct_b_scan", false).unwrap();
    assert!(
        wait_until(|| publ.subscribers() == 1, 10),
        "no subscriber connected"
    );
    for i in 0..5u32 {
        publ.publish(&Image {
            header: Header {
                seq: i,
                stamp: Time::from_s(100.0 + i as f64),
                frame_id: "oct".into(),
            },
            height: 1024,
            width: 1000,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 1000,
            data: vec![i as u8; 1024 * 1000],
        });
    }
    for i in 0..5u32 {
        let img = sub.recv_timeout(Duration::from_secs(5)).unwrap().unwrap();
        assert_eq!(img.header.seq, i);
        assert_eq!(img.data.len(), 1024 * 1000);
        assert_eq!(img.data[999], i as u8);
    }
    // A second subscriber after the publisher: it connects at registration.
    let c = Node::new(NodeOptions::new(&m.uri, "late_node")).unwrap();
    let late = c.subscribe::<Image>("/oct_b_scan", 4).unwrap();
    assert!(wait_until(|| publ.subscribers() == 2, 10));
    publ.publish(&Image::default());
    assert!(late.recv_timeout(Duration::from_secs(5)).unwrap().is_ok());
    // A subscriber of the wrong type is refused, the right one keeps working.
    let wrong = c.subscribe::<Vector3>("/oct_b_scan", 4).unwrap();
    publ.publish(&Image::default());
    assert!(sub.recv_timeout(Duration::from_secs(5)).unwrap().is_ok());
    assert!(wrong.recv_timeout(Duration::from_millis(300)).is_none());
}

#[test]
fn rostopic_sees_our_messages_and_we_see_rostopics() {
    let Some(m) = master() else { return };
    let n = Node::new(NodeOptions::new(&m.uri, "mocomp_test")).unwrap();
    let mut publ = n
        .advertise::<Vector3>("/eyerobot2/desiredTipVelocities", false)
        .unwrap();
    let echo = Command::new("rostopic")
        .args(["echo", "-n", "1", "/eyerobot2/desiredTipVelocities"])
        .env("ROS_MASTER_URI", &m.uri)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("rostopic");
    assert!(
        wait_until(|| publ.subscribers() == 1, 20),
        "rostopic did not connect"
    );
    publ.publish(&Vector3 {
        x: 0.0,
        y: 0.0,
        z: -0.08,
    });
    let out = echo.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("z: -0.08"), "rostopic echo printed: {text}");

    let sub = n.subscribe::<RosString>("/chatter", 8).unwrap();
    let mut pub_cmd = Command::new("rostopic")
        .args([
            "pub",
            "-r",
            "10",
            "/chatter",
            "std_msgs/String",
            "data: hello",
        ])
        .env("ROS_MASTER_URI", &m.uri)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let got = sub.recv_timeout(Duration::from_secs(20));
    let _ = pub_cmd.kill();
    let _ = pub_cmd.wait();
    assert_eq!(
        got.expect("nothing from rostopic pub").unwrap().data,
        "hello"
    );
}

#[test]
fn a_master_that_is_not_running_is_a_clear_error() {
    let uri = format!("http://127.0.0.1:{}/", free_port());
    match Node::new(NodeOptions::new(&uri, "x")) {
        Err(e @ RosError::MasterUnreachable { .. }) => {
            assert!(e.to_string().contains("is roscore running"), "{e}")
        }
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a node without a master"),
    }
}
