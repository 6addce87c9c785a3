//! Counts of bad input from the network, by kind. Every malformed,
//! oversized or truncated thing a peer sends is counted here and logged
//! (the first few of each kind, then every power of two), never a crash.

use std::collections::BTreeMap;
use std::sync::Mutex;

/// Bad input seen by one node, by kind.
#[derive(Debug, Default)]
pub struct NetStats {
    counts: Mutex<BTreeMap<&'static str, u64>>,
}

/// Kinds of bad input.
pub mod kind {
    /// An HTTP request or reply over the size caps (headers or body).
    pub const HTTP_OVERSIZED: &str = "oversized HTTP message";
    /// An HTTP message that is not HTTP, or cut short.
    pub const HTTP_MALFORMED: &str = "malformed HTTP message";
    /// An XML-RPC body that does not parse (or nests too deep).
    pub const XMLRPC_MALFORMED: &str = "malformed XML-RPC call";
    /// More concurrent XML-RPC connections than the server serves.
    pub const XMLRPC_BUSY: &str = "XML-RPC connection refused (too many at once)";
    /// A TCPROS connection header that does not parse or is too large.
    pub const TCPROS_HEADER: &str = "bad TCPROS header";
    /// A TCPROS frame over the topic's cap.
    pub const TCPROS_OVERSIZED: &str = "oversized TCPROS frame";
    /// A TCPROS frame cut short by its peer.
    pub const TCPROS_TRUNCATED: &str = "truncated TCPROS frame";
    /// Messages a slow subscriber of ours did not take in time (dropped
    /// from its own queue).
    pub const SLOW_SUBSCRIBER: &str = "message dropped for a slow subscriber";
}

impl NetStats {
    /// Counts one bad input of `kind`; logs it while rare.
    pub fn bad(&self, kind: &'static str, detail: &dyn std::fmt::Display) {
        let n = {
            let mut c = self.counts.lock().unwrap_or_else(|p| p.into_inner());
            let n = c.entry(kind).or_insert(0);
            *n += 1;
            *n
        };
        if n <= 3 || n.is_power_of_two() {
            log::warn!("{kind}: {detail} ({n} so far)");
        }
    }

    /// The counts so far.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        self.counts
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .map(|(k, v)| (k.to_string(), *v))
            .collect()
    }

    /// How many of `kind` so far.
    pub fn count(&self, kind: &str) -> u64 {
        self.counts
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(kind)
            .copied()
            .unwrap_or(0)
    }
}
