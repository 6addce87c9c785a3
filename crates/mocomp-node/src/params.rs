//! Node parameters from the ROS parameter server: the node's private
//! namespace (`~`, as a launch file's `<param>` tags set it) and the
//! command line's `_name:=value`, over the hardware file. A parameter is a
//! hardware key, bare (`z_sign`) or with its section (`robot/z_sign`,
//! `oct/geometry/rows`), or one of the loop's: `config` (the experiment)
//! and `controller`. Unknown names and bad values are errors naming them.

use crate::config::NodeConfig;
use crate::NodeError;
use mocomp_ros::xmlrpc::Value;

/// Bare names of the hardware keys and their sections.
pub const HARDWARE_KEYS: &[(&str, &str)] = &[
    ("oct", "scan_period_s"),
    ("oct", "mono16_shift"),
    ("oct", "max_bscan_gap_s"),
    ("oct", "min_frame_gap_s"),
    ("robot", "z_sign"),
    ("robot", "pose_timeout_s"),
    ("robot", "needle_axis"),
    ("robot", "retract_um"),
    ("node", "state_prefix"),
    ("node", "stale_after_s"),
    ("node", "duration_s"),
    ("node", "start_task"),
    ("node", "task_topic"),
    ("node", "task_state_topic"),
    ("node", "pump_topic"),
    ("node", "pump_type"),
    ("node", "realtime"),
    ("node", "rt_priority"),
    ("node", "cpus"),
    ("ros", "image_topic"),
    ("ros", "crtk"),
    ("ros", "pose_topic"),
    ("ros", "velocity_topic"),
    ("ros", "connect_timeout_s"),
];

/// Keys needed before the parameter server can be asked.
const COMMAND_LINE_ONLY: &[&str] = &["node/name", "ros/master_uri", "ros/ros_ip"];

/// What the parameters set besides the hardware.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoopParams {
    /// `config`: the experiment (a preset or a TOML file).
    pub config: Option<String>,
    /// `controller`: paper or predictive (empty: the config's).
    pub controller: Option<String>,
}

/// Flattens a parameter tree into `a/b/c` names, in order.
pub fn flatten(prefix: &str, v: &Value, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Struct(members) => {
            for (k, v) in members {
                let name = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}/{k}")
                };
                flatten(&name, v, out);
            }
        }
        v => out.push((prefix.to_string(), v.clone())),
    }
}

fn to_toml(v: &Value) -> toml::Value {
    match v {
        Value::Int(i) => toml::Value::Integer(*i),
        Value::Bool(b) => toml::Value::Boolean(*b),
        Value::Double(d) => toml::Value::Float(*d),
        Value::Str(s) => toml::Value::String(s.clone()),
        Value::Array(a) => toml::Value::Array(a.iter().map(to_toml).collect()),
        Value::Struct(m) => {
            toml::Value::Table(m.iter().map(|(k, v)| (k.clone(), to_toml(v))).collect())
        }
    }
}

fn as_text(v: &Value, name: &str) -> Result<String, NodeError> {
    match v {
        Value::Str(s) => Ok(s.clone()),
        other => Err(NodeError::Config(format!(
            "parameter ~{name}: expected a string, got {other:?}"
        ))),
    }
}

/// Applies `params` (in order: later ones win) to `hw`.
pub fn apply(hw: &mut NodeConfig, params: &[(String, Value)]) -> Result<LoopParams, NodeError> {
    let mut lp = LoopParams::default();
    let mut table = toml::Value::try_from(&*hw)
        .map_err(|e| NodeError::Config(format!("the hardware config as TOML: {e}")))?;
    for (name, v) in params {
        match name.as_str() {
            "config" => {
                lp.config = Some(as_text(v, name)?);
                continue;
            }
            "controller" => {
                lp.controller = Some(as_text(v, name)?);
                continue;
            }
            _ => {}
        }
        let path: Vec<&str> = if name.contains('/') {
            name.split('/').collect()
        } else {
            match HARDWARE_KEYS.iter().find(|(_, k)| k == name) {
                Some((section, k)) => vec![section, k],
                None => {
                    return Err(NodeError::Config(format!(
                        "unknown parameter ~{name} (a hardware key such as z_sign or robot/z_sign, or config, controller)"
                    )))
                }
            }
        };
        let joined = path.join("/");
        if COMMAND_LINE_ONLY.contains(&joined.as_str()) {
            return Err(NodeError::Config(format!(
                "parameter ~{name}: {joined} is needed before the parameter server is asked; set it on the command line"
            )));
        }
        let (last, parents) = path.split_last().unwrap_or((&"", &[]));
        let mut t = &mut table;
        for p in parents {
            let Some(tab) = t.as_table_mut() else {
                return Err(NodeError::Config(format!(
                    "parameter ~{name}: `{p}` is not a section"
                )));
            };
            t = tab
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(Default::default()));
        }
        let Some(tab) = t.as_table_mut() else {
            return Err(NodeError::Config(format!(
                "parameter ~{name}: not a section"
            )));
        };
        tab.insert(last.to_string(), to_toml(v));
    }
    // The command line's ROS arguments are not part of the file.
    let args = std::mem::take(&mut hw.ros.args);
    *hw = table
        .try_into()
        .map_err(|e| NodeError::Config(format!("parameters from the parameter server: {e}")))?;
    hw.ros.args = args;
    Ok(lp)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mocomp_ros::xmlrpc::s;

    /// Bare and sectioned names, nested trees, the loop's names; unknown
    /// names and wrong types are errors that name them.
    #[test]
    fn parameters_set_hardware_keys() {
        let mut hw = NodeConfig::default();
        hw.ros.args.name = Some("kept".into());
        let tree = Value::Struct(vec![
            ("z_sign".into(), Value::Int(1)),
            (
                "oct".into(),
                Value::Struct(vec![
                    ("scan_period_s".into(), Value::Double(0.2)),
                    (
                        "geometry".into(),
                        Value::Struct(vec![("rows".into(), Value::Int(512))]),
                    ),
                ]),
            ),
            ("velocity_topic".into(), s("cmd")),
            ("controller".into(), s("predictive")),
        ]);
        let mut flat = Vec::new();
        flatten("", &tree, &mut flat);
        assert_eq!(flat[1].0, "oct/scan_period_s");
        let lp = apply(&mut hw, &flat).unwrap();
        assert_eq!(hw.robot.z_sign, 1.0);
        assert_eq!(hw.ros.args.name.as_deref(), Some("kept"));
        assert_eq!(hw.oct.scan_period_s, 0.2);
        assert_eq!(hw.oct.geometry.rows, 512);
        assert_eq!(hw.ros.velocity_topic.as_deref(), Some("cmd"));
        assert_eq!(lp.controller.as_deref(), Some("predictive"));
        for (bad, says) in [
            (("wobble", Value::Int(1)), "wobble"),
            (("z_sign", s("up")), "z_sign"),
            (("robot/nope", Value::Int(1)), "nope"),
            (("node/name", s("x")), "command line"),
            (("config", Value::Int(3)), "config"),
        ] {
            let e = apply(&mut NodeConfig::default(), &[(bad.0.to_string(), bad.1)])
                .unwrap_err()
                .to_string();
            assert!(e.contains(says), "{e}");
        }
    }

    /// The table of bare names is the hardware file's keys, all of them.
    #[test]
    fn the_bare_names_are_the_hardware_keys() {
        let mut hw = NodeConfig::default();
        hw.ros.pose_topic = Some("p".into());
        hw.ros.velocity_topic = Some("v".into());
        hw.node.duration_s = Some(1.0);
        let t = toml::Value::try_from(&hw).unwrap();
        let mut keys = Vec::new();
        for (section, v) in t.as_table().unwrap() {
            for (k, v) in v.as_table().unwrap() {
                if !v.is_table() && !COMMAND_LINE_ONLY.contains(&format!("{section}/{k}").as_str())
                {
                    keys.push((section.clone(), k.clone()));
                }
            }
        }
        let mut table: Vec<(String, String)> = HARDWARE_KEYS
            .iter()
            .map(|(s, k)| (s.to_string(), k.to_string()))
            .collect();
        keys.sort();
        table.sort();
        assert_eq!(keys, table);
    }
}
