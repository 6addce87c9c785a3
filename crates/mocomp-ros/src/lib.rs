//! A small ROS 1 client in plain Rust (std threads and the `log` facade; no
//! C++ ROS, no async runtime): the master and slave XML-RPC APIs, TCPROS publishers and
//! subscribers, and the handful of ROS 1 messages mocomp exchanges with the
//! authors' OCT and robot nodes (`../shared/reference/authors-setup.md`).
//!
//! Why our own: the protocol is small and stable, and the Rust clients on
//! crates.io pull in an async runtime, an HTTP stack and OpenSSL (about 230
//! crates) for what is here a few hundred lines. Interoperability is tested
//! against a real `roscore` and `rostopic` (the integration tests of
//! `mocomp-cli`).

pub mod image;
pub mod msg;
pub mod names;
pub mod node;
pub mod publisher;
pub mod stats;
pub mod tcpros;
pub mod testing;
pub mod xmlrpc;

pub use image::ImageError;
pub use msg::RosMessage;
pub use names::{Names, RosArgs};
pub use node::{default_host, Node, NodeOptions, Subscriber};
pub use publisher::{EmergencyMessage, Publisher};
pub use stats::NetStats;

/// Everything that can go wrong talking ROS.
#[derive(Debug, thiserror::Error)]
pub enum RosError {
    #[error(
        "cannot reach the ROS master at {uri}: {source} (is roscore running? check ROS_MASTER_URI)"
    )]
    MasterUnreachable {
        uri: String,
        #[source]
        source: std::io::Error,
    },
    #[error("network error talking to {peer}: {source}")]
    Io {
        peer: String,
        #[source]
        source: std::io::Error,
    },
    #[error("bad URI `{0}` (expected http://HOST:PORT/)")]
    BadUri(String),
    #[error("malformed XML-RPC from {peer}: {what}")]
    XmlRpc { peer: String, what: String },
    #[error("the ROS master refused {call}: {message}")]
    MasterRefused { call: String, message: String },
    #[error("malformed TCPROS header: {0}")]
    Header(String),
    #[error("topic `{topic}`: the peer speaks {theirs}, we speak {ours}")]
    TypeMismatch {
        topic: String,
        theirs: String,
        ours: String,
    },
    #[error("cannot decode {ty}: {what}")]
    Decode { ty: &'static str, what: String },
    #[error("the node is shut down")]
    Shutdown,
}
