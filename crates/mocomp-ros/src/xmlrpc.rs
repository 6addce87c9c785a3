//! The subset of XML-RPC that the ROS 1 master and slave APIs use: ints,
//! booleans, doubles, strings, arrays (structs are parsed and kept as
//! key/value lists), over HTTP/1.x with `Content-Length`.

use crate::stats::{kind, NetStats};
use crate::RosError;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// An XML-RPC value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    Int(i64),
    Bool(bool),
    Double(f64),
    Str(String),
    Array(Vec<Value>),
    Struct(Vec<(String, Value)>),
}

impl Value {
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_array(&self) -> Option<&[Value]> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }
    /// A ROS API reply `[code, statusMessage, value]`: the value when code is 1.
    pub fn ros_result(self, call: &str) -> Result<Value, RosError> {
        let Value::Array(mut a) = self else {
            return Err(RosError::MasterRefused {
                call: call.into(),
                message: "reply is not [code, message, value]".into(),
            });
        };
        if a.len() != 3 {
            return Err(RosError::MasterRefused {
                call: call.into(),
                message: format!("reply has {} elements, expected 3", a.len()),
            });
        }
        let v = a.pop().unwrap_or(Value::Int(0));
        let msg = a[1].as_str().unwrap_or("").to_string();
        match a[0].as_int() {
            Some(1) => Ok(v),
            _ => Err(RosError::MasterRefused {
                call: call.into(),
                message: msg,
            }),
        }
    }
    fn write(&self, out: &mut String) {
        out.push_str("<value>");
        match self {
            Value::Int(i) => {
                out.push_str("<i4>");
                out.push_str(&i.to_string());
                out.push_str("</i4>");
            }
            Value::Bool(b) => {
                out.push_str(if *b {
                    "<boolean>1</boolean>"
                } else {
                    "<boolean>0</boolean>"
                });
            }
            Value::Double(d) => {
                out.push_str("<double>");
                out.push_str(&format!("{d:?}"));
                out.push_str("</double>");
            }
            Value::Str(s) => {
                out.push_str("<string>");
                escape(s, out);
                out.push_str("</string>");
            }
            Value::Array(a) => {
                out.push_str("<array><data>");
                for v in a {
                    v.write(out);
                }
                out.push_str("</data></array>");
            }
            Value::Struct(m) => {
                out.push_str("<struct>");
                for (k, v) in m {
                    out.push_str("<member><name>");
                    escape(k, out);
                    out.push_str("</name>");
                    v.write(out);
                    out.push_str("</member>");
                }
                out.push_str("</struct>");
            }
        }
        out.push_str("</value>");
    }
}

/// Shorthand for a string value.
pub fn s(v: &str) -> Value {
    Value::Str(v.to_string())
}

fn escape(s: &str, out: &mut String) {
    for c in s.chars() {
        match c {
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '&' => out.push_str("&amp;"),
            _ => out.push(c),
        }
    }
}

fn unescape(s: &str) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    s.replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&quot;", "\"")
        .replace("&apos;", "'")
        .replace("&amp;", "&")
}

/// Encodes a method call.
pub fn encode_call(method: &str, params: &[Value]) -> String {
    let mut out = String::from("<?xml version=\"1.0\"?><methodCall><methodName>");
    escape(method, &mut out);
    out.push_str("</methodName><params>");
    for p in params {
        out.push_str("<param>");
        p.write(&mut out);
        out.push_str("</param>");
    }
    out.push_str("</params></methodCall>");
    out
}

/// Encodes a successful method response.
pub fn encode_response(v: &Value) -> String {
    let mut out = String::from("<?xml version=\"1.0\"?><methodResponse><params><param>");
    v.write(&mut out);
    out.push_str("</param></params></methodResponse>");
    out
}

/// A cursor over an XML document that knows only what XML-RPC needs.
struct Xml<'a> {
    s: &'a str,
    pos: usize,
    /// Nesting of arrays and structs so far.
    depth: usize,
}

/// Deepest nesting of arrays and structs we parse (ROS uses 3 or 4).
pub const MAX_XML_DEPTH: usize = 32;

impl<'a> Xml<'a> {
    fn skip_ws(&mut self) {
        let rest = &self.s[self.pos..];
        self.pos += rest.len() - rest.trim_start().len();
    }
    /// Skips `<?...?>` and comments.
    fn skip_misc(&mut self) {
        loop {
            self.skip_ws();
            let rest = &self.s[self.pos..];
            if rest.starts_with("<?") {
                match rest.find("?>") {
                    Some(i) => self.pos += i + 2,
                    None => return,
                }
            } else if rest.starts_with("<!--") {
                match rest.find("-->") {
                    Some(i) => self.pos += i + 3,
                    None => return,
                }
            } else {
                return;
            }
        }
    }
    /// The next tag, if the next thing is a tag: (name, is_close, is_empty).
    fn peek_tag(&mut self) -> Option<(&'a str, bool, bool, usize)> {
        self.skip_misc();
        let rest = &self.s[self.pos..];
        if !rest.starts_with('<') {
            return None;
        }
        let end = rest.find('>')?;
        let inner = &rest[1..end];
        let (close, inner) = match inner.strip_prefix('/') {
            Some(i) => (true, i),
            None => (false, inner),
        };
        let (empty, inner) = match inner.strip_suffix('/') {
            Some(i) => (true, i),
            None => (false, inner),
        };
        let name = inner.split_whitespace().next().unwrap_or("");
        Some((name, close, empty, end + 1))
    }
    fn open(&mut self, name: &str) -> Result<bool, String> {
        match self.peek_tag() {
            Some((n, false, empty, len)) if n == name => {
                self.pos += len;
                Ok(empty)
            }
            other => Err(format!(
                "expected <{name}>, found {}",
                other.map_or("text".to_string(), |t| format!(
                    "<{}{}>",
                    if t.1 { "/" } else { "" },
                    t.0
                ))
            )),
        }
    }
    fn close(&mut self, name: &str) -> Result<(), String> {
        match self.peek_tag() {
            Some((n, true, _, len)) if n == name => {
                self.pos += len;
                Ok(())
            }
            _ => Err(format!("expected </{name}>")),
        }
    }
    /// Raw text up to the next `<`.
    fn text(&mut self) -> &'a str {
        let rest = &self.s[self.pos..];
        let end = rest.find('<').unwrap_or(rest.len());
        self.pos += end;
        &rest[..end]
    }
    fn value(&mut self) -> Result<Value, String> {
        if self.open("value")? {
            return Ok(Value::Str(String::new()));
        }
        // Untyped text is a string.
        let save = self.pos;
        let raw = self.text();
        if self.s[self.pos..].starts_with("</value") {
            self.close("value")?;
            return Ok(Value::Str(unescape(raw)));
        }
        self.pos = save;
        let (tag, _, empty, len) = self.peek_tag().ok_or("expected a typed value")?;
        self.pos += len;
        if matches!(tag, "array" | "struct") {
            self.depth += 1;
            if self.depth > MAX_XML_DEPTH {
                return Err(format!("nested deeper than {MAX_XML_DEPTH}"));
            }
        }
        let v = if empty {
            match tag {
                "string" => Value::Str(String::new()),
                "nil" => Value::Str(String::new()),
                "array" => Value::Array(Vec::new()),
                "struct" => Value::Struct(Vec::new()),
                t => return Err(format!("empty <{t}/>")),
            }
        } else {
            match tag {
                "i4" | "int" | "i8" => {
                    let t = self.text().trim();
                    Value::Int(t.parse().map_err(|_| format!("bad int `{t}`"))?)
                }
                "boolean" => Value::Bool(self.text().trim() == "1"),
                "double" => {
                    let t = self.text().trim();
                    Value::Double(t.parse().map_err(|_| format!("bad double `{t}`"))?)
                }
                "string" => Value::Str(unescape(self.text())),
                "array" => {
                    let mut items = Vec::new();
                    if !self.open("data")? {
                        while let Some((n, false, _, _)) = self.peek_tag() {
                            if n != "value" {
                                break;
                            }
                            items.push(self.value()?);
                        }
                        self.close("data")?;
                    }
                    Value::Array(items)
                }
                "struct" => {
                    let mut members = Vec::new();
                    while let Some((n, false, _, _)) = self.peek_tag() {
                        if n != "member" {
                            break;
                        }
                        self.open("member")?;
                        self.open("name")?;
                        let k = unescape(self.text());
                        self.close("name")?;
                        let v = self.value()?;
                        self.close("member")?;
                        members.push((k, v));
                    }
                    Value::Struct(members)
                }
                t => return Err(format!("unsupported type <{t}>")),
            }
        };
        if !empty {
            self.close(tag)?;
        }
        if matches!(tag, "array" | "struct") {
            self.depth -= 1;
        }
        self.close("value")?;
        Ok(v)
    }
    fn params(&mut self) -> Result<Vec<Value>, String> {
        let mut out = Vec::new();
        if self.open("params")? {
            return Ok(out);
        }
        while let Some((n, false, _, _)) = self.peek_tag() {
            if n != "param" {
                break;
            }
            self.open("param")?;
            out.push(self.value()?);
            self.close("param")?;
        }
        self.close("params")?;
        Ok(out)
    }
}

/// Parses a method call into its name and parameters.
pub fn parse_call(body: &str) -> Result<(String, Vec<Value>), String> {
    let mut x = Xml {
        s: body,
        pos: 0,
        depth: 0,
    };
    x.open("methodCall")?;
    x.open("methodName")?;
    let name = unescape(x.text().trim());
    x.close("methodName")?;
    let params = match x.peek_tag() {
        Some(("params", false, _, _)) => x.params()?,
        _ => Vec::new(),
    };
    Ok((name, params))
}

/// Parses a method response: its single value, or the fault's text.
pub fn parse_response(body: &str) -> Result<Result<Value, String>, String> {
    let mut x = Xml {
        s: body,
        pos: 0,
        depth: 0,
    };
    x.open("methodResponse")?;
    match x.peek_tag() {
        Some(("fault", false, _, _)) => {
            x.open("fault")?;
            let v = x.value()?;
            Ok(Err(format!("{v:?}")))
        }
        _ => {
            let mut p = x.params()?;
            if p.is_empty() {
                return Err("response without a value".into());
            }
            Ok(Ok(p.swap_remove(0)))
        }
    }
}

/// Splits `http://host:port/...` into `host:port`.
pub fn host_port(uri: &str) -> Result<String, RosError> {
    let rest = uri
        .strip_prefix("http://")
        .or_else(|| uri.strip_prefix("rosrpc://"))
        .ok_or_else(|| RosError::BadUri(uri.to_string()))?;
    let hp = rest.split('/').next().unwrap_or("");
    if hp.is_empty() || !hp.contains(':') {
        return Err(RosError::BadUri(uri.to_string()));
    }
    Ok(hp.to_string())
}

/// Caps on what one HTTP message may make us read.
#[derive(Debug, Clone, Copy)]
pub struct HttpLimits {
    /// Longest header line (bytes).
    pub max_line: usize,
    /// Most header lines.
    pub max_headers: usize,
    /// Largest body (bytes).
    pub max_body: usize,
}

impl HttpLimits {
    /// What the slave API accepts: ROS calls are a few kB.
    pub const SERVER: HttpLimits = HttpLimits {
        max_line: 8 << 10,
        max_headers: 64,
        max_body: 1 << 20,
    };
    /// What we accept from a master: `getSystemState` of a large system.
    pub const CLIENT: HttpLimits = HttpLimits {
        max_line: 8 << 10,
        max_headers: 64,
        max_body: 16 << 20,
    };
}

/// Why an HTTP message was not read.
#[derive(Debug)]
pub enum HttpError {
    Io(std::io::Error),
    /// Over a cap (what, how much).
    Oversized(String),
    Malformed(String),
}

impl std::fmt::Display for HttpError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            HttpError::Io(e) => write!(f, "{e}"),
            HttpError::Oversized(w) | HttpError::Malformed(w) => f.write_str(w),
        }
    }
}

impl From<HttpError> for std::io::Error {
    fn from(e: HttpError) -> Self {
        match e {
            HttpError::Io(e) => e,
            e => std::io::Error::new(std::io::ErrorKind::InvalidData, e.to_string()),
        }
    }
}

/// One line of at most `max` bytes (its end included).
fn read_line_capped(
    r: &mut impl BufRead,
    max: usize,
    out: &mut Vec<u8>,
) -> Result<usize, HttpError> {
    out.clear();
    let n = r
        .by_ref()
        .take(max as u64 + 1)
        .read_until(b'\n', out)
        .map_err(HttpError::Io)?;
    if n > max {
        return Err(HttpError::Oversized(format!(
            "header line over {max} bytes"
        )));
    }
    Ok(n)
}

/// Reads one HTTP message (headers + `Content-Length` body) within
/// `limits`; returns the first line and the body. Nothing a peer declares
/// is allocated before it is checked against the caps.
pub fn read_http(r: &mut impl BufRead, limits: HttpLimits) -> Result<(String, String), HttpError> {
    let mut line = Vec::new();
    if read_line_capped(r, limits.max_line, &mut line)? == 0 {
        return Err(HttpError::Malformed(
            "connection closed before a request".into(),
        ));
    }
    let first = String::from_utf8_lossy(&line).into_owned();
    let mut len: Option<usize> = None;
    let mut headers = 0usize;
    loop {
        if read_line_capped(r, limits.max_line, &mut line)? == 0 {
            return Err(HttpError::Malformed("headers cut short".into()));
        }
        let l = String::from_utf8_lossy(&line);
        let l = l.trim_end();
        if l.is_empty() {
            break;
        }
        headers += 1;
        if headers > limits.max_headers {
            return Err(HttpError::Oversized(format!(
                "more than {} header lines",
                limits.max_headers
            )));
        }
        if let Some((k, v)) = l.split_once(':') {
            if k.trim().eq_ignore_ascii_case("content-length") {
                let n: u64 = v
                    .trim()
                    .parse()
                    .map_err(|_| HttpError::Malformed(format!("Content-Length `{}`", v.trim())))?;
                if n > limits.max_body as u64 {
                    return Err(HttpError::Oversized(format!(
                        "Content-Length {n} over {} bytes",
                        limits.max_body
                    )));
                }
                len = Some(n as usize);
            }
        }
    }
    let mut body = Vec::new();
    match len {
        Some(n) => {
            body.resize(n, 0);
            r.read_exact(&mut body).map_err(HttpError::Io)?;
        }
        None => {
            r.take(limits.max_body as u64 + 1)
                .read_to_end(&mut body)
                .map_err(HttpError::Io)?;
            if body.len() > limits.max_body {
                return Err(HttpError::Oversized(format!(
                    "body over {} bytes",
                    limits.max_body
                )));
            }
        }
    }
    Ok((first, String::from_utf8_lossy(&body).into_owned()))
}

/// Calls `method` at `uri` (a ROS master or slave API) with a timeout.
pub fn call(
    uri: &str,
    method: &str,
    params: &[Value],
    timeout: Duration,
) -> Result<Value, RosError> {
    let hp = host_port(uri)?;
    let addr = hp
        .to_socket_addrs()
        .map_err(|e| RosError::MasterUnreachable {
            uri: uri.to_string(),
            source: e,
        })?
        .next()
        .ok_or_else(|| RosError::BadUri(uri.to_string()))?;
    let io = |e: std::io::Error| RosError::MasterUnreachable {
        uri: uri.to_string(),
        source: e,
    };
    let stream = TcpStream::connect_timeout(&addr, timeout).map_err(io)?;
    stream.set_read_timeout(Some(timeout)).map_err(io)?;
    stream.set_write_timeout(Some(timeout)).map_err(io)?;
    let body = encode_call(method, params);
    let req = format!(
        "POST /RPC2 HTTP/1.1\r\nHost: {hp}\r\nUser-Agent: mocomp\r\nContent-Type: text/xml\r\nConnection: close\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    let mut w = stream.try_clone().map_err(io)?;
    w.write_all(req.as_bytes()).map_err(io)?;
    let (status, body) =
        read_http(&mut BufReader::new(stream), HttpLimits::CLIENT).map_err(|e| io(e.into()))?;
    if !status.contains(" 200") {
        return Err(RosError::XmlRpc {
            peer: uri.into(),
            what: format!("HTTP status `{}`", status.trim()),
        });
    }
    match parse_response(&body) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(fault)) => Err(RosError::MasterRefused {
            call: method.into(),
            message: fault,
        }),
        Err(what) => Err(RosError::XmlRpc {
            peer: uri.into(),
            what,
        }),
    }
}

/// A handler of incoming calls: method name and parameters to a value.
pub type Handler = dyn Fn(&str, &[Value]) -> Value + Send + Sync;

/// Most XML-RPC connections served at once; more are closed at once
/// (counted): a flood of connections cannot exhaust threads.
pub const MAX_CONNECTIONS: usize = 32;

/// Serves XML-RPC calls on `listener` until `stop` is set (one thread per
/// connection, at most [`MAX_CONNECTIONS`] at once; connections are closed
/// after one call; 5 s to send a request, 5 s to take the reply). Bad
/// requests are answered where possible, counted in `stats`, never fatal.
pub fn serve(
    listener: TcpListener,
    handler: Arc<Handler>,
    stop: Arc<AtomicBool>,
    stats: Arc<NetStats>,
) {
    // Non-blocking accept so that `stop` is seen.
    if listener.set_nonblocking(true).is_err() {
        return;
    }
    let active = Arc::new(AtomicUsize::new(0));
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                if active.fetch_add(1, Ordering::SeqCst) >= MAX_CONNECTIONS {
                    active.fetch_sub(1, Ordering::SeqCst);
                    stats.bad(kind::XMLRPC_BUSY, &peer);
                    continue;
                }
                let (h, st, act) = (handler.clone(), stats.clone(), active.clone());
                let spawned =
                    std::thread::Builder::new()
                        .name("ros-xmlrpc".into())
                        .spawn(move || {
                            serve_one(stream, &*h, &st, &peer.to_string());
                            act.fetch_sub(1, Ordering::SeqCst);
                        });
                if spawned.is_err() {
                    active.fetch_sub(1, Ordering::SeqCst);
                    stats.bad(kind::XMLRPC_BUSY, &"no thread for the connection");
                }
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn serve_one(stream: TcpStream, h: &Handler, stats: &NetStats, peer: &str) {
    let _ = stream.set_nonblocking(false);
    let _ = stream.set_read_timeout(Some(Duration::from_secs(5)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(5)));
    let Ok(mut w) = stream.try_clone() else {
        return;
    };
    let mut r = BufReader::new(stream);
    let reply = match read_http(&mut r, HttpLimits::SERVER) {
        Ok((_, body)) => match parse_call(&body) {
            Ok((m, p)) => h(&m, &p),
            Err(e) => {
                stats.bad(kind::XMLRPC_MALFORMED, &format!("from {peer}: {e}"));
                fault(&format!("malformed call: {e}"))
            }
        },
        Err(HttpError::Oversized(what)) => {
            stats.bad(kind::HTTP_OVERSIZED, &format!("from {peer}: {what}"));
            let _ = w.write_all(
                b"HTTP/1.1 413 Payload Too Large\r\nConnection: close\r\nContent-Length: 0\r\n\r\n",
            );
            return;
        }
        Err(e) => {
            stats.bad(kind::HTTP_MALFORMED, &format!("from {peer}: {e}"));
            return;
        }
    };
    let body = encode_response(&reply);
    let resp = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: text/xml\r\nConnection: close\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    );
    let _ = w.write_all(resp.as_bytes());
}

fn fault(msg: &str) -> Value {
    Value::Array(vec![
        Value::Int(-1),
        Value::Str(msg.to_string()),
        Value::Int(0),
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn call_and_response_round_trip() {
        let params = vec![
            s("/mocomp"),
            s("oct_b_scan"),
            Value::Array(vec![Value::Array(vec![s("TCPROS")])]),
            Value::Int(-3),
            Value::Bool(true),
            Value::Double(0.25),
            s("a<b&c"),
        ];
        let (m, p) = parse_call(&encode_call("requestTopic", &params)).unwrap();
        assert_eq!(m, "requestTopic");
        assert_eq!(p, params);
        let v = Value::Array(vec![Value::Int(1), s("ok"), Value::Array(vec![])]);
        assert_eq!(parse_response(&encode_response(&v)).unwrap().unwrap(), v);
    }

    #[test]
    fn parses_what_python_sends() {
        // As Python's xmlrpc.client writes them: untyped strings, <int>,
        // whitespace between elements, an empty array.
        let body = "<?xml version='1.0'?>\n<methodResponse>\n<params>\n<param>\n<value><array><data>\n<value><int>1</int></value>\n<value><string>Registered [/x] as publisher of [/t]</string></value>\n<value><array><data>\n<value>http://host:1234/</value>\n</data></array></value>\n</data></array></value>\n</param>\n</params>\n</methodResponse>\n";
        let v = parse_response(body).unwrap().unwrap();
        let r = v.ros_result("registerPublisher").unwrap();
        assert_eq!(r, Value::Array(vec![s("http://host:1234/")]));
        let empty = "<?xml version='1.0'?><methodResponse><params><param><value><array><data>\n<value><int>1</int></value><value><string></string></value><value><array><data>\n</data></array></value></data></array></value></param></params></methodResponse>";
        let v = parse_response(empty).unwrap().unwrap();
        assert_eq!(v.ros_result("x").unwrap(), Value::Array(vec![]));
        let fault = "<methodResponse><fault><value><struct><member><name>faultCode</name><value><int>1</int></value></member></struct></value></fault></methodResponse>";
        assert!(parse_response(fault).unwrap().is_err());
    }

    #[test]
    fn malformed_xml_is_an_error_not_a_panic() {
        for bad in ["", "<methodResponse>", "<methodCall><methodName>x", "<a><b>", "<methodResponse><params><param><value><i4>zz</i4></value></param></params></methodResponse>"] {
            assert!(parse_response(bad).is_err() || parse_call(bad).is_err(), "{bad}");
        }
        let refused = Value::Array(vec![Value::Int(-1), s("no"), Value::Int(0)]);
        assert!(matches!(
            refused.ros_result("registerSubscriber"),
            Err(RosError::MasterRefused { .. })
        ));
        assert!(host_port("ftp://x").is_err());
        assert_eq!(
            host_port("http://localhost:11311/").unwrap(),
            "localhost:11311"
        );
    }
}
