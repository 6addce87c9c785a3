//! The catkin package (`ros/mocomp`) under the real `roslaunch` (Debian's
//! ros-core, installed by `.ci/run`): `bench.launch` starts the twin-node
//! and the node in a namespace with a remapped image topic and a private
//! parameter; ROS's own tools see the node, its commands and its log;
//! `rosnode kill` stops it with zero velocity as the last command the twin's
//! robot received. Without ROS this test fails unless `MOCOMP_SKIP_ROS=1`.

mod common;

use common::{tmp, wait_for, Proc};
use mocomp_ros::testing::master;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::time::Duration;

/// A ROS tool with the test's environment.
fn ros_cmd(tool: &str, uri: &str, home: &Path) -> Command {
    let mut c = Command::new(tool);
    c.env("ROS_MASTER_URI", uri)
        .env("ROS_HOME", home)
        .env(
            "ROS_PACKAGE_PATH",
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../ros"),
        )
        .env("MOCOMP_BIN", env!("CARGO_BIN_EXE_mocomp"));
    c
}

fn output(mut c: Command) -> String {
    let o: Output = c.stderr(Stdio::piped()).output().expect("a ROS tool runs");
    String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr)
}

const CONFIG: &str = r#"
name = "bench"
seed = 5
duration_s = 40.0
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
# The paper's controller (the default): the launch file's `controller`
# parameter picks the predictive one.
[segmenter]
kind = "classical"
# Between the two processes the transport is real: the twin's robot keeps
# its servo cycle only (as tests/ros_loop.rs).
[twin.robot]
latency_s = 0.005
"#;

#[test]
fn roslaunch_starts_the_package_and_rosnode_kill_stops_the_robot() {
    let Some(m) = master() else { return };
    let uri = m.uri.clone();
    let d = tmp("roslaunch");
    let home = d.join("ros_home");
    let cfg = d.join("bench.toml");
    std::fs::write(&cfg, CONFIG).unwrap();
    let twin_stats = d.join("twin.json");
    let node_stats = d.join("node.json");
    // /rosout heard from before the nodes start.
    let rosout_file = std::fs::File::create(d.join("rosout.txt")).unwrap();
    let _rosout = Proc(
        ros_cmd("rostopic", &uri, &home)
            .args(["echo", "/rosout"])
            .stdout(rosout_file)
            .stderr(Stdio::null())
            .spawn()
            .expect("rostopic"),
    );
    let launch_log = std::fs::File::create(d.join("launch.log")).unwrap();
    // z_sign 1 for both: the node has it only as a private parameter (its
    // default is -1, with which the loop would run away).
    let mut launch = Proc(
        ros_cmd("roslaunch", &uri, &home)
            .args([
                "mocomp",
                "bench.launch",
                &format!("experiment:={}", cfg.display()),
                "z_sign:=1",
                "controller:=predictive",
                &format!(
                    "twin_args:=--stats {} --command-timeout 0",
                    twin_stats.display()
                ),
                &format!("node_args:=--stats {}", node_stats.display()),
            ])
            .stdout(launch_log.try_clone().unwrap())
            .stderr(launch_log)
            .spawn()
            .expect("roslaunch (Debian's ros-core)"),
    );
    wait_for("both nodes in rosnode list", 30, || {
        let l = output({
            let mut c = ros_cmd("rosnode", &uri, &home);
            c.arg("list");
            c
        });
        l.contains("/bench/mocomp") && l.contains("/bench/twin")
    });
    // The remapped image topic is the one in use, on both sides.
    let topics = output({
        let mut c = ros_cmd("rostopic", &uri, &home);
        c.args(["info", "/bench/oct/b_scan"]);
        c
    });
    assert!(
        topics.contains("/bench/twin") && topics.contains("/bench/mocomp"),
        "rostopic info /bench/oct/b_scan: {topics}"
    );
    let ping = output({
        let mut c = ros_cmd("rosnode", &uri, &home);
        c.args(["ping", "-c", "1", "/bench/mocomp"]);
        c
    });
    assert!(ping.contains("xmlrpc reply"), "rosnode ping: {ping}");
    let info = output({
        let mut c = ros_cmd("rosnode", &uri, &home);
        c.args(["info", "/bench/mocomp"]);
        c
    });
    assert!(
        info.contains("/eyerobot2/desiredTipVelocities") && info.contains("/rosout"),
        "rosnode info: {info}"
    );
    // Commands flow: non-zero ones once the loop engaged.
    let mut nonzero = 0;
    wait_for("non-zero commands on the velocity topic", 40, || {
        let e = output({
            let mut c = ros_cmd("rostopic", &uri, &home);
            c.args(["echo", "-n", "20", "/eyerobot2/desiredTipVelocities"]);
            c
        });
        nonzero = e
            .lines()
            .filter(|l| l.trim_start().starts_with("z: ") && l.trim() != "z: 0.0")
            .count();
        nonzero > 0
    });
    // Compensate for a while, then kill the node over ROS.
    std::thread::sleep(Duration::from_secs(8));
    let kill = output({
        let mut c = ros_cmd("rosnode", &uri, &home);
        c.args(["kill", "/bench/mocomp"]);
        c
    });
    assert!(kill.contains("killed"), "rosnode kill: {kill}");
    wait_for("the node's stats after rosnode kill", 20, || {
        node_stats.is_file()
    });
    std::thread::sleep(Duration::from_secs(1));
    // roslaunch ends the twin on SIGINT; it then writes its figures.
    // SAFETY: a signal to our own child.
    unsafe {
        libc::kill(launch.0.id() as i32, libc::SIGINT);
    }
    wait_for("roslaunch to end", 30, || {
        launch.0.try_wait().ok().flatten().is_some()
    });
    let tw: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&twin_stats).unwrap()).unwrap();
    let last = &tw["last_command_mm_per_s"];
    assert_eq!(
        (last[0].as_f64(), last[1].as_f64()),
        (Some(0.0), Some(0.0)),
        "the last command the twin's robot received: {tw}"
    );
    let rms = tw["rms_error_um"].as_f64().unwrap();
    let max = tw["max_abs_error_um"].as_f64().unwrap();
    let launch_text = std::fs::read_to_string(d.join("launch.log")).unwrap();
    eprintln!(
        "bench over roslaunch: {} commands received, max |e| {max:.1} um, RMS {rms:.1} um while driven",
        tw["commands_received"]
    );
    // The predictive controller (the `controller` parameter; the config
    // says paper, whose loop errs ~30 um RMS here) holds within a few um;
    // with the `z_sign` parameter ignored (-1 against the twin's 1) the
    // loop runs away: errors of millimetres.
    assert!(
        rms < 10.0 && max < 40.0,
        "the loop did not hold: max {max:.1} um, RMS {rms:.1} um\n{launch_text}"
    );
    assert!(
        launch_text.contains("shut down over ROS"),
        "the node did not say why it stopped:\n{launch_text}"
    );
    let rosout = std::fs::read_to_string(d.join("rosout.txt")).unwrap();
    assert!(
        rosout.contains("name: \"/bench/mocomp\"") && rosout.contains("shut down over ROS"),
        "/rosout: {rosout}"
    );
    // roslaunch's __log:= file holds the node's log too.
    let logs: Vec<_> = walk(&home.join("log"))
        .into_iter()
        .filter(|p| p.to_string_lossy().contains("bench-mocomp"))
        .collect();
    assert!(
        logs.iter().any(|p| std::fs::read_to_string(p)
            .is_ok_and(|t| t.contains("INFO") && t.contains("/bench/mocomp"))),
        "no node log under {}: {logs:?}",
        home.display()
    );
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    if let Ok(rd) = std::fs::read_dir(dir) {
        for e in rd.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
    }
    out
}
