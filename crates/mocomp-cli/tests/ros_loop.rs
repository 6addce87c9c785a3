//! The loop over a real ROS master (Debian's `rosmaster`, installed by
//! `.ci/run`): `twin-node` and `node` as separate processes, `rostopic` as a
//! client we did not write, and bad input sent by a publisher of our own.
//! Without ROS these tests fail unless `MOCOMP_SKIP_ROS=1`.

mod common;

use common::{json, sigterm, spawn, tmp};
use mocomp_ros::msg::{Float64, Header, Image, RosString, Time, Vector3};
use mocomp_ros::testing::{free_port, master};
use mocomp_ros::{Node, NodeOptions};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The loop runs in real time: one ROS test at a time.
static SERIAL: Mutex<()> = Mutex::new(());

const CONFIG: &str = r#"
name = "ros-loop"
seed = 5
duration_s = 20.0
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
# At a turning point, as every preset. The twin-node takes its reference
# at the instant the node announces (/mocomp/engaged_stamp_s), as in
# process; a reference taken when the first non-zero command arrives would
# lag by the transport latency (mid-stroke ~v x latency).
engage = "at_turning_point"
[controller]
kind = "predictive"
# Engage at the measured turning point, without the predictive
# controller's own checks (docs/control.md, section 3): over ROS the
# node's scan timing differs from the in-process run's, and a turning
# point declined in one run but not the other engages 2.5 s apart on this
# 5 s sinusoid (or after the 6 s limit, mid-stroke). This test compares the
# transport and the supervisor, not the engagement policy.
engage_quiet_s = 0.0
engage_settled_scans = 0
[segmenter]
kind = "classical"
"#;

/// The robot's own servo delay in the twin-node, s (the twin's default
/// 0.02 s robot latency less the ROS transport the two processes really
/// have between them).
const TWIN_NODE_SERVO_S: f64 = 0.005;

/// B-scans stream by default (`pipeline.stream_bscans`): the node measures
/// each B-scan as it arrives and the predictive controller fuses its sample
/// before the B5-scan is complete; its recording replays to the same
/// commands.
#[test]
fn twin_node_and_node_close_the_loop_over_a_real_master() {
    close_the_loop("ros_loop", true);
}

/// The same loop measuring whole B5-scans only (`stream_bscans = false`).
#[test]
fn the_node_measures_whole_b5_scans_when_asked() {
    close_the_loop("ros_loop_whole", false);
}

/// `CONFIG` with B-scans streamed (the default) or whole B5-scans only.
fn config(streams: bool) -> String {
    if streams {
        CONFIG.to_string()
    } else {
        format!("{CONFIG}\n[pipeline]\nstream_bscans = false\n")
    }
}

/// Runs `twin-node` and `node` on [`config`], checks the loop over ROS
/// against the same run in process, and replays the node's recording.
fn close_the_loop(name: &str, streams: bool) {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp(name);
    let config = config(streams);
    let cfg = d.join("loop.toml");
    std::fs::write(&cfg, &config).unwrap();
    let cfg_s = cfg.to_str().unwrap();
    // The twin's robot latency models ROS-over-TCP plus a servo cycle
    // (docs/twin.md); between the two processes the transport is real, so
    // the twin-node's robot keeps the servo cycle only.
    let twin_cfg = d.join("twin.toml");
    std::fs::write(
        &twin_cfg,
        format!("{config}\n[twin.robot]\nlatency_s = {TWIN_NODE_SERVO_S}\n"),
    )
    .unwrap();
    let twin_stats = d.join("twin.json");
    let node_stats = d.join("node.json");
    let mut twin = spawn(
        &[
            "twin-node",
            twin_cfg.to_str().unwrap(),
            "--duration",
            "40",
            "--stats",
            twin_stats.to_str().unwrap(),
        ],
        &uri,
        &d.join("twin.log"),
    );
    std::thread::sleep(Duration::from_millis(500));
    let rec = d.join("node.mcap");
    let mut node = spawn(
        &[
            "node",
            "--config",
            cfg_s,
            "--stats",
            node_stats.to_str().unwrap(),
            "--record",
            rec.to_str().unwrap(),
        ],
        &uri,
        &d.join("node.log"),
    );
    // The node's own state topics.
    let me = Node::new(NodeOptions::new(&uri, "/state_listener")).unwrap();
    let distance = me
        .subscribe::<Float64>("/mocomp/tip_distance_um", 10_000)
        .unwrap();
    let supervisor = me
        .subscribe::<RosString>("/mocomp/supervisor", 100)
        .unwrap();
    // A client we did not write sees the commands on the authors' topic.
    let echo = Command::new("rostopic")
        .args(["echo", "-n", "3", "/eyerobot2/desiredTipVelocities"])
        .env("ROS_MASTER_URI", &uri)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("rostopic");
    let echo_out = echo.wait_with_output().unwrap();
    let echoed = String::from_utf8_lossy(&echo_out.stdout).to_string();
    assert!(
        echoed.matches("z: ").count() >= 3,
        "rostopic echo printed: {echoed}"
    );
    std::thread::sleep(Duration::from_secs(15));
    let mut distances = Vec::new();
    while let Some(m) = distance.try_recv() {
        distances.push(m.unwrap().data);
    }
    assert!(
        distances.len() > 50,
        "{} tip distances heard",
        distances.len()
    );
    // The measured tip-to-ILM distance: the start height (100-400 um) held.
    // A single scan's tip estimate can be off (a needle fit on a bad
    // scan), so the check is on the bulk of them.
    let mut finite: Vec<f64> = distances
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    finite.sort_by(f64::total_cmp);
    let inside = finite.iter().filter(|d| **d > 50.0 && **d < 500.0).count();
    assert!(
        finite.len() * 10 >= distances.len() * 9 && inside * 10 >= finite.len() * 9,
        "{distances:?}"
    );
    let median = finite[finite.len() / 2];
    assert!(
        median > 80.0 && median < 450.0,
        "median {median}: {distances:?}"
    );
    let states: Vec<String> = std::iter::from_fn(|| supervisor.try_recv())
        .map(|m| m.unwrap().data)
        .collect();
    assert!(!states.is_empty(), "no supervisor state");
    // Killing the node stops the robot.
    let st = sigterm(&mut node);
    assert!(
        st.success(),
        "node exit: {st:?}; log: {}",
        std::fs::read_to_string(d.join("node.log")).unwrap()
    );
    std::thread::sleep(Duration::from_millis(500));
    let st = sigterm(&mut twin);
    assert!(st.success(), "twin-node exit: {st:?}");
    let tw = json(&twin_stats);
    let nd = json(&node_stats);
    let last = tw["last_command_mm_per_s"].as_array().unwrap();
    assert_eq!(last[1].as_f64(), Some(0.0), "twin stats: {tw}");
    assert_eq!(last[0].as_f64(), Some(0.0));
    assert_eq!(
        tw["reference"].as_str(),
        Some("announced engagement"),
        "the twin-node did not hear the node's engagement instant: {tw}"
    );
    let driven = tw["driven_s"].as_f64().unwrap();
    assert!(driven > 10.0, "driven for {driven} s only: {tw}");
    assert!(nd["scans"].as_u64().unwrap() > 100, "{nd}");
    assert_eq!(nd["problems"], serde_json::json!({}), "{nd}");
    // The same experiment in process, with the pipeline latency the node
    // measured (the twin's own default, 15 ms, is half of it; the in-process
    // loop would otherwise be judged with less latency than it had).
    let p50_s = nd["latency_ms_p50"].as_f64().unwrap() / 1000.0;
    let cfg_in = d.join("inproc.toml");
    std::fs::write(
        &cfg_in,
        format!("{config}\n[twin.timing]\nprocessing_s = {p50_s}\n"),
    )
    .unwrap();
    let out = d.join("inproc");
    let o = common::mocomp(&[
        "run",
        cfg_in.to_str().unwrap(),
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let m = json(&out.join("metrics.json"));
    let (max_in, rms_in) = (
        m["max_abs_error_um"].as_f64().unwrap(),
        m["rms_error_um"].as_f64().unwrap(),
    );
    let (max_ros, rms_ros) = (
        tw["max_abs_error_um"].as_f64().unwrap(),
        tw["rms_error_um"].as_f64().unwrap(),
    );
    eprintln!(
        "over ROS: max {max_ros:.2} um, RMS {rms_ros:.2} um; in process: max {max_in:.2} um, RMS {rms_in:.2} um; latency p50 {:.2} ms, p99 {:.2} ms; command interval p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        nd["latency_ms_p50"].as_f64().unwrap_or(f64::NAN),
        nd["latency_ms_p99"].as_f64().unwrap_or(f64::NAN),
        nd["command_interval_ms_p50"].as_f64().unwrap_or(f64::NAN),
        nd["command_interval_ms_p99"].as_f64().unwrap_or(f64::NAN),
        nd["command_interval_ms_max"].as_f64().unwrap_or(f64::NAN),
    );
    assert!(
        max_ros <= 2.0 * max_in,
        "max {max_ros} vs {max_in} in process"
    );
    // Twice the in-process RMS plus 0.5 um: the loop over ROS has a floor
    // of ~0.6 um RMS here (transport jitter, its own engagement instant),
    // against ~0.33 um in process; a plain ratio of 2 failed in 3 of 7
    // runs, with whole B5-scans as with streamed B-scans (ratios
    // 1.74-2.12).
    assert!(
        rms_ros <= 2.0 * rms_in + 0.5,
        "RMS {rms_ros} vs {rms_in} in process"
    );
    // The node's recording replays offline to the same commands.
    let report = d.join("replay.json");
    let o = common::mocomp(&[
        "replay",
        rec.to_str().unwrap(),
        "--out",
        report.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = json(&report);
    let n = r["report"]["commands"].as_u64().unwrap();
    assert!(n > 500, "{r}");
    assert_eq!(r["report"]["identical"].as_u64(), Some(n), "{r}");
    assert_eq!(r["complete"].as_bool(), Some(true), "{r}");
    let streamed = r["report"]["bscans_reused"].as_u64().unwrap();
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    if !streams {
        assert_eq!(streamed, 0, "{r}");
    } else {
        // About five per B5-scan.
        let scans = nd["scans"].as_u64().unwrap();
        assert!(
            streamed >= 4 * scans,
            "{streamed} B-scans for {scans} B5-scans: {r}"
        );
        assert!(log.contains("B-scans stream"), "{log}");
    }
    std::fs::remove_file(&rec).unwrap();
}

#[test]
fn a_master_that_is_not_running_is_retried_then_a_clear_error() {
    // Needs no ROS: nothing listens on the port.
    let port = free_port().to_string();
    let uri = format!("http://127.0.0.1:{port}/");
    let t0 = Instant::now();
    let o = common::mocomp(&["node", "--master-uri", &uri, "--connect-timeout", "1.5"]);
    let waited = t0.elapsed();
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("is roscore running") && e.contains("retrying"),
        "{e}"
    );
    assert!(
        waited >= Duration::from_millis(1400),
        "gave up after {waited:?}"
    );
    let o = common::mocomp(&["twin-node", "--master-uri", &uri, "--connect-timeout", "0"]);
    assert_eq!(o.status.code(), Some(2));
    let o = common::mocomp(&["node", "--z-sign", "2"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--z-sign"));
}

fn image(seq: u32, t_s: f64, w: u32, h: u32, enc: &str, bpp: u32) -> Image {
    Image {
        header: Header {
            seq,
            stamp: Time::from_s(t_s),
            frame_id: "oct".into(),
        },
        height: h,
        width: w,
        encoding: enc.into(),
        is_bigendian: 0,
        step: w * bpp,
        data: vec![40; (w * h * bpp) as usize],
    }
}

fn now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// B-scans stream by default (the predictive controller, the classical
/// segmenter): a stale B5-scan is caught at its first B-scan.
#[test]
fn bad_input_never_crashes_the_node_or_moves_the_robot() {
    bad_input("ros_bad_input", true);
}

/// The same with whole B5-scans: a stale one is caught when complete.
#[test]
fn bad_input_never_crashes_the_whole_scan_node() {
    bad_input("ros_bad_input_whole", false);
}

/// Feeds the node bad images on [`config`].
fn bad_input(name: &str, streams: bool) {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp(name);
    let cfg = d.join("loop.toml");
    std::fs::write(&cfg, config(streams)).unwrap();
    let stats = d.join("node.json");
    let mut node = spawn(
        &[
            "node",
            "--config",
            cfg.to_str().unwrap(),
            "--stats",
            stats.to_str().unwrap(),
        ],
        &uri,
        &d.join("node.log"),
    );
    let me = Node::new(NodeOptions::new(&uri, "/bad_oct")).unwrap();
    let mut images = me.advertise::<Image>("oct_b_scan", false).unwrap();
    let cmds = me
        .subscribe::<Vector3>("/eyerobot2/desiredTipVelocities", 10_000)
        .unwrap();
    let t0 = Instant::now();
    while images.subscribers() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the node never subscribed"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut seq = 0;
    let mut send = |img: Image| {
        images.publish(&img);
        std::thread::sleep(Duration::from_millis(20));
    };
    for _ in 0..2 {
        // Wrong size.
        for _ in 0..5 {
            seq += 1;
            send(image(seq, now_s(), 640, 480, "mono8", 1));
        }
        // Wrong encoding.
        for _ in 0..5 {
            seq += 1;
            send(image(seq, now_s(), 1000, 1024, "rgb8", 3));
        }
        // Data shorter than the header says.
        let mut short = image(seq, now_s(), 1000, 1024, "mono8", 1);
        short.data.truncate(1000);
        send(short);
        // A B5-scan with a missing B-scan: 3, a gap, then 2.
        for k in 0..5 {
            seq += 1;
            if k == 3 {
                std::thread::sleep(Duration::from_millis(150));
            }
            send(image(seq, now_s(), 1000, 1024, "mono16", 2));
        }
        // A stale B5-scan (stamped 5 s ago).
        let old = now_s() - 5.0;
        for k in 0..5 {
            seq += 1;
            send(image(seq, old + 0.02 * k as f64, 1000, 1024, "mono8", 1));
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let st = sigterm(&mut node);
    assert!(st.success(), "node crashed: {st:?}");
    let mut n = 0;
    while let Some(c) = cmds.try_recv() {
        let c = c.unwrap();
        assert_eq!((c.x, c.y, c.z), (0.0, 0.0, 0.0), "the robot was moved");
        n += 1;
    }
    assert!(n > 10, "only {n} commands heard");
    let s = json(&stats);
    let p = &s["problems"];
    for reason in [
        "wrong image size",
        "bad image",
        "B5-scan with a missing B-scan",
        if streams {
            "stale B-scan"
        } else {
            "stale B5-scan"
        },
    ] {
        assert!(
            p[reason].as_u64().unwrap_or(0) >= 1,
            "{reason} not logged: {s}"
        );
    }
    let log = std::fs::read_to_string(d.join("node.log")).unwrap();
    assert!(log.contains("unsupported image encoding `rgb8`"), "{log}");
    assert!(log.contains("640 x 480 pixels"), "{log}");
    assert_eq!(s["scans"].as_u64(), Some(0), "{s}");
}

#[test]
fn a_pose_that_stops_arriving_makes_the_supervisor_hold() {
    let _g = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp("ros_pose_lost");
    let cfg = d.join("loop.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let cfg_s = cfg.to_str().unwrap();
    let twin_stats = d.join("twin.json");
    let node_stats = d.join("node.json");
    let mut twin = spawn(
        &[
            "twin-node",
            cfg_s,
            "--duration",
            "40",
            "--pose-stop-after",
            "5",
            "--command-timeout",
            "0",
            "--stats",
            twin_stats.to_str().unwrap(),
        ],
        &uri,
        &d.join("twin.log"),
    );
    std::thread::sleep(Duration::from_millis(300));
    let mut node = spawn(
        &[
            "node",
            "--config",
            cfg_s,
            "--stats",
            node_stats.to_str().unwrap(),
        ],
        &uri,
        &d.join("node.log"),
    );
    let me = Node::new(NodeOptions::new(&uri, "/listener")).unwrap();
    let cmds = me
        .subscribe::<Vector3>("/eyerobot2/desiredTipVelocities", 100_000)
        .unwrap();
    std::thread::sleep(Duration::from_secs(9));
    let mut heard: Vec<(Instant, f64)> = Vec::new();
    while let Some(c) = cmds.try_recv() {
        heard.push((Instant::now(), c.unwrap().z));
    }
    assert!(
        heard.iter().any(|c| c.1 != 0.0),
        "the loop never moved the robot"
    );
    // From well after the pose stopped, every command is zero.
    std::thread::sleep(Duration::from_secs(2));
    let mut late = 0;
    while let Some(c) = cmds.try_recv() {
        assert_eq!(c.unwrap().z, 0.0, "moved without a pose");
        late += 1;
    }
    assert!(
        late > 50,
        "the node went quiet ({late} commands) instead of holding"
    );
    sigterm(&mut node);
    sigterm(&mut twin);
    let nd = json(&node_stats);
    assert!(
        nd["supervisor"]["pose_lost"].as_u64().unwrap_or(0) >= 1,
        "{nd}"
    );
    assert!(
        nd["problems"]["pose stopped arriving"]
            .as_u64()
            .unwrap_or(0)
            >= 1,
        "{nd}"
    );
}
