//! ROS 1 command-line and naming conventions, as rospy and roscpp apply
//! them: the special arguments roslaunch appends (`__name:=`, `__ns:=`,
//! `__log:=`, `__ip:=`, `__hostname:=`, `__master:=`), remappings
//! (`from:=to`), private parameters (`_name:=value`), the `ROS_NAMESPACE`,
//! `ROS_IP`, `ROS_HOSTNAME` and `ROS_MASTER_URI` variables, and name
//! resolution (global `/a`, relative `a`, private `~a`, then remapping).

use crate::xmlrpc::Value;

/// The ROS arguments of a command line (everything of the form `a:=b`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosArgs {
    /// `__name:=`: the node's base name.
    pub name: Option<String>,
    /// `__ns:=`: the node's namespace.
    pub namespace: Option<String>,
    /// `__log:=`: the file the node logs to.
    pub log: Option<String>,
    /// `__ip:=` / `__hostname:=`: the address others reach us at.
    pub host: Option<String>,
    /// `__master:=`: the master's URI.
    pub master: Option<String>,
    /// `from:=to`, as written.
    pub remaps: Vec<(String, String)>,
    /// `_name:=value`: private parameters, values read as YAML scalars.
    pub params: Vec<(String, Value)>,
}

/// Why a command line's ROS arguments cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NameError {
    #[error("`{0}`: ROS names are letters, digits, `_` and `/` (a leading `~` for private)")]
    Invalid(String),
    #[error("`{arg}`: unknown special argument `{key}` (__name, __ns, __log, __ip, __hostname, __master)")]
    Special { arg: String, key: String },
}

impl RosArgs {
    /// Splits `args` into the ROS arguments and the others (in order).
    pub fn split(
        args: impl IntoIterator<Item = String>,
    ) -> Result<(RosArgs, Vec<String>), NameError> {
        let mut ros = RosArgs::default();
        let mut rest = Vec::new();
        for a in args {
            let Some((k, v)) = a.split_once(":=") else {
                rest.push(a);
                continue;
            };
            if let Some(key) = k.strip_prefix("__") {
                let slot = match key {
                    "name" => &mut ros.name,
                    "ns" => &mut ros.namespace,
                    "log" => &mut ros.log,
                    "ip" | "hostname" => &mut ros.host,
                    "master" => &mut ros.master,
                    _ => {
                        return Err(NameError::Special {
                            arg: a.clone(),
                            key: k.to_string(),
                        })
                    }
                };
                *slot = Some(v.to_string());
            } else if let Some(p) = k.strip_prefix('_') {
                check(p, &a)?;
                ros.params.push((p.to_string(), yaml_scalar(v)));
            } else {
                check(k, &a)?;
                check(v, &a)?;
                ros.remaps.push((k.to_string(), v.to_string()));
            }
        }
        Ok((ros, rest))
    }
}

fn check(name: &str, arg: &str) -> Result<(), NameError> {
    let body = name.strip_prefix('~').unwrap_or(name);
    let ok = !body.is_empty()
        && body
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/')
        && !body.contains("//");
    if ok {
        Ok(())
    } else {
        Err(NameError::Invalid(arg.to_string()))
    }
}

/// A command-line value as rospy reads it (YAML): booleans, integers,
/// floats, else a string (quotes stripped).
pub fn yaml_scalar(v: &str) -> Value {
    match v {
        "true" | "True" | "TRUE" => return Value::Bool(true),
        "false" | "False" | "FALSE" => return Value::Bool(false),
        _ => {}
    }
    if let Ok(i) = v.parse::<i64>() {
        return Value::Int(i);
    }
    if let Ok(d) = v.parse::<f64>() {
        if v.chars().any(|c| c.is_ascii_digit()) {
            return Value::Double(d);
        }
    }
    let unq = v
        .strip_prefix('"')
        .and_then(|s| s.strip_suffix('"'))
        .or_else(|| v.strip_prefix('\'').and_then(|s| s.strip_suffix('\'')))
        .unwrap_or(v);
    Value::Str(unq.to_string())
}

/// A node's namespace, full name and remappings: how it resolves names.
#[derive(Debug, Clone, PartialEq)]
pub struct Names {
    /// The namespace, `/` or `/a/b` (no trailing `/`).
    namespace: String,
    /// The node's global name, `/a/b/node`.
    node: String,
    /// Resolved `from` -> resolved `to`.
    remaps: Vec<(String, String)>,
}

fn join(ns: &str, name: &str) -> String {
    let name = name.trim_start_matches('/');
    if ns == "/" || ns.is_empty() {
        format!("/{name}")
    } else {
        format!("{}/{name}", ns.trim_end_matches('/'))
    }
}

fn canonical(ns: &str) -> String {
    let t = ns.trim_matches('/');
    if t.is_empty() {
        "/".into()
    } else {
        format!("/{t}")
    }
}

impl Names {
    /// The names of a node whose configured name is `name` (relative to
    /// the namespace, or global with a leading `/`), under the command
    /// line's `__name`, `__ns` and remappings, and `ROS_NAMESPACE` from
    /// `env_namespace`.
    pub fn new(
        name: &str,
        args: &RosArgs,
        env_namespace: Option<&str>,
    ) -> Result<Names, NameError> {
        let ns = canonical(args.namespace.as_deref().or(env_namespace).unwrap_or("/"));
        let base = args.name.as_deref().unwrap_or(name);
        check(base, base)?;
        let node = join(&ns, base);
        let mut n = Names {
            namespace: ns,
            node,
            remaps: Vec::new(),
        };
        n.remaps = args
            .remaps
            .iter()
            .map(|(f, t)| (n.resolve_plain(f), n.resolve_plain(t)))
            .collect();
        Ok(n)
    }

    /// A node named `name` at the root, no remappings.
    pub fn plain(name: &str) -> Names {
        let node = canonical(name);
        Names {
            namespace: "/".into(),
            node,
            remaps: Vec::new(),
        }
    }

    /// The node's global name.
    pub fn node(&self) -> &str {
        &self.node
    }

    /// The node's namespace.
    pub fn namespace(&self) -> &str {
        &self.namespace
    }

    fn resolve_plain(&self, name: &str) -> String {
        if let Some(p) = name.strip_prefix('~') {
            join(&self.node, p)
        } else if name.starts_with('/') {
            canonical(name)
        } else {
            join(&self.namespace, name)
        }
    }

    /// `name` as a global name: private and relative names resolved, then
    /// remapped.
    pub fn resolve(&self, name: &str) -> String {
        let r = self.resolve_plain(name);
        self.remaps
            .iter()
            .find(|(f, _)| *f == r)
            .map_or(r, |(_, t)| t.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(v: &[&str]) -> (RosArgs, Vec<String>) {
        RosArgs::split(v.iter().map(|s| s.to_string())).unwrap()
    }

    /// What roslaunch appends, split from the node's own flags.
    #[test]
    fn splits_what_roslaunch_appends() {
        let (r, rest) = args(&[
            "--config",
            "paper-fig4a",
            "oct_b_scan:=/oct/b_scan",
            "_z_sign:=1",
            "_name_x:=abc",
            "_f:=0.5",
            "_b:=true",
            "__name:=mc",
            "__log:=/tmp/x.log",
        ]);
        assert_eq!(rest, vec!["--config", "paper-fig4a"]);
        assert_eq!(r.name.as_deref(), Some("mc"));
        assert_eq!(r.log.as_deref(), Some("/tmp/x.log"));
        assert_eq!(r.remaps, vec![("oct_b_scan".into(), "/oct/b_scan".into())]);
        assert_eq!(
            r.params,
            vec![
                ("z_sign".into(), Value::Int(1)),
                ("name_x".into(), Value::Str("abc".into())),
                ("f".into(), Value::Double(0.5)),
                ("b".into(), Value::Bool(true)),
            ]
        );
        assert!(RosArgs::split(["__bogus:=1".to_string()]).is_err());
        assert!(RosArgs::split(["a b:=c".to_string()]).is_err());
    }

    /// Global, relative and private names, under a namespace and remaps.
    #[test]
    fn resolves_as_rospy_does() {
        let (r, _) = args(&["__name:=mc", "oct_b_scan:=/oct/b_scan", "~out:=cmd"]);
        let n = Names::new("/mocomp", &r, Some("/lab/")).unwrap();
        assert_eq!(n.node(), "/lab/mc");
        assert_eq!(n.namespace(), "/lab");
        assert_eq!(n.resolve("oct_b_scan"), "/oct/b_scan");
        assert_eq!(n.resolve("/lab/oct_b_scan"), "/oct/b_scan");
        assert_eq!(n.resolve("pose"), "/lab/pose");
        assert_eq!(n.resolve("/eye_robot/FrameEE"), "/eye_robot/FrameEE");
        assert_eq!(n.resolve("~ilm"), "/lab/mc/ilm");
        assert_eq!(n.resolve("~out"), "/lab/cmd");
        // No namespace, no __name: the configured name as it is.
        let n = Names::new("/mocomp", &RosArgs::default(), None).unwrap();
        assert_eq!(n.node(), "/mocomp");
        assert_eq!(n.resolve("~ilm"), "/mocomp/ilm");
        assert_eq!(n.resolve("oct_b_scan"), "/oct_b_scan");
        // ROS_NAMESPACE places a configured name in it.
        let n = Names::new("mocomp", &RosArgs::default(), Some("/lab")).unwrap();
        assert_eq!(n.node(), "/lab/mocomp");
        assert_eq!(Names::plain("x").node(), "/x");
    }
}
