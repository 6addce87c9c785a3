//! The paper's whole procedure over a real master: the twin-node as the
//! OCT, the robot (its needle's orientation in the pose) and the syringe
//! pump; the node inserts along that axis to the target depth, triggers
//! the pump and compensates while it injects. The twin judges the
//! injection as the in-process runner does, and the outcome is the
//! in-process run's for the same seed. Then the same through operator
//! requests on the task topic (`insert`, `inject`, `retract`). Without ROS
//! this test fails unless `MOCOMP_SKIP_ROS=1`.

mod common;

use common::{json, sigterm, spawn, tmp};
use mocomp_ros::msg::RosString;
use mocomp_ros::testing::master;
use mocomp_ros::{Node, NodeOptions};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const CONFIG: &str = r#"
name = "ros-injection"
seed = 4
duration_s = 60.0
[motion]
kind = "sinusoid"
amplitude_um = 100.0
period_s = 5.0
phase_rad = 0.0
random_phase = true
[task]
kind = "injection"
trials = 1
start_height_um = [150.0, 400.0]
target_depth = 0.4
vmax_mm_per_s = 0.4
tolerance = 0.1
retract_mm_per_s = 0.2
volume_ml = 0.1
rate_ml_per_min = 1.0
insertion_timeout_s = 30.0
[controller]
kind = "predictive"
[segmenter]
kind = "classical"
[twin.robot]
latency_s = 0.005
"#;

/// Runs the twin-node and the node, makes the operator's requests (each
/// once the previous one's state is heard) until the injection ended;
/// returns the twin's and the node's figures.
fn over_ros(
    d: &Path,
    uri: &str,
    node_extra: &[&str],
    requests: &[(&str, &str)],
) -> (serde_json::Value, serde_json::Value) {
    let cfg = d.join("inject.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let cfg_s = cfg.to_str().unwrap();
    let (twin_stats, node_stats) = (d.join("twin.json"), d.join("node.json"));
    let mut twin = spawn(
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
    std::thread::sleep(Duration::from_millis(500));
    let mut args = vec![
        "node",
        "--config",
        cfg_s,
        "--stats",
        node_stats.to_str().unwrap(),
    ];
    args.extend_from_slice(node_extra);
    let mut node = spawn(&args, uri, &d.join("node.log"));
    let me = Node::new(NodeOptions::new(uri, "/operator")).unwrap();
    let states = me
        .subscribe::<RosString>("/mocomp/task_state", 100)
        .unwrap();
    let mut say = me.advertise::<RosString>("/mocomp/task", false).unwrap();
    let mut heard = Vec::new();
    let wait_state = |prefix: &str, secs: u64, heard: &mut Vec<String>| {
        let t0 = Instant::now();
        loop {
            if heard.iter().any(|s: &String| s.starts_with(prefix)) {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(secs),
                "no task state `{prefix}...` within {secs} s; heard {heard:?}\n{}",
                std::fs::read_to_string(d.join("node.log")).unwrap_or_default()
            );
            if let Some(Ok(s)) = states.recv_timeout(Duration::from_millis(100)) {
                heard.push(s.data);
            }
        }
    };
    for (request, then) in requests {
        let t0 = Instant::now();
        while say.subscribers() == 0 {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "the node never subscribed to its task topic"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        say.publish(&RosString {
            data: request.to_string(),
        });
        wait_state(then, 60, &mut heard);
    }
    wait_state("inject: done", 60, &mut heard);
    std::thread::sleep(Duration::from_millis(500));
    sigterm(&mut node);
    sigterm(&mut twin);
    eprintln!("task states: {heard:?}");
    (json(&twin_stats), json(&node_stats))
}

#[test]
fn an_injection_over_ros_ends_as_in_process() {
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp("ros_injection");
    // In process, the same config and seed.
    let cfg = d.join("inject.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let out = d.join("inproc");
    let o = Command::new(env!("CARGO_BIN_EXE_mocomp"))
        .args([
            "run",
            cfg.to_str().unwrap(),
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let trials = std::fs::read_to_string(out.join("trials.csv")).unwrap();
    let row: Vec<&str> = trials.lines().nth(1).unwrap().split(',').collect();
    // trial,inserted,insertion_time_s,success,vitreous,rpe_violation,...
    let in_process = if row[5] == "true" {
        "rpe_violation"
    } else if row[4] == "true" {
        "vitreous"
    } else if row[3] == "true" {
        "bleb"
    } else {
        "incomplete"
    };

    // The config's injection, at the node's start.
    let (tw, nd) = over_ros(&d, &uri, &[], &[]);
    let inj = &tw["injection"];
    eprintln!("in process: {in_process} ({trials}); over ROS: {inj}");
    assert_eq!(
        inj["outcome"].as_str(),
        Some(in_process),
        "twin: {tw}\nnode: {nd}"
    );
    assert!(inj["pumped_s"].as_f64().unwrap() >= 5.9, "{inj}");
    let last = &tw["last_command_mm_per_s"];
    assert_eq!((last[0].as_f64(), last[1].as_f64()), (Some(0.0), Some(0.0)));

    // The same through an operator's requests: the node starts idle (a
    // private parameter), inserts, then injects at the depth reached.
    let d2 = tmp("ros_injection_requests");
    let (tw, nd) = over_ros(
        &d2,
        &uri,
        &["_start_task:=idle"],
        &[
            ("insert 0.4", "insert: at depth"),
            ("inject 6", "inject: done"),
            ("retract", "retracted"),
        ],
    );
    let inj = &tw["injection"];
    eprintln!("by request: {inj}; node tasks {}", nd["tasks"]);
    assert_eq!(
        inj["outcome"].as_str(),
        Some("bleb"),
        "twin: {tw}\nnode: {nd}"
    );
    assert!(inj["pumped_s"].as_f64().unwrap() >= 5.9, "{inj}");
    let tasks = nd["tasks"].to_string();
    assert!(
        tasks.contains("insert: at depth")
            && tasks.contains("inject: done")
            && tasks.contains("retracted"),
        "{tasks}"
    );
    // Withdrawn: the tip ends above the ILM, the robot stopped.
    let last = &tw["last_command_mm_per_s"];
    assert_eq!((last[0].as_f64(), last[1].as_f64()), (Some(0.0), Some(0.0)));
}
