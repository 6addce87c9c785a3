//! The subset of XML-RPC that the ROS 1 master and slave APIs use: ints,
//! booleans, doubles, strings, arrays (structs are parsed and kept as
//! key/value lists), over HTTP/1.x with `Content-Length`.

use crate::RosError;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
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
}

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
    let mut x = Xml { s: body, pos: 0 };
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
    let mut x = Xml { s: body, pos: 0 };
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

/// Reads one HTTP message (headers + `Content-Length` body); returns the
/// first line and the body.
fn read_http(stream: &mut BufReader<TcpStream>) -> std::io::Result<(String, String)> {
    let mut first = String::new();
    stream.read_line(&mut first)?;
    let mut len: Option<usize> = None;
    loop {
        let mut line = String::new();
        if stream.read_line(&mut line)? == 0 {
            break;
        }
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            if k.trim().eq_ignore_ascii_case("content-length") {
                len = v.trim().parse().ok();
            }
        }
    }
    let mut body = Vec::new();
    match len {
        Some(n) => {
            body.resize(n, 0);
            stream.read_exact(&mut body)?;
        }
        None => {
            stream.read_to_end(&mut body)?;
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
    let (status, body) = read_http(&mut BufReader::new(stream)).map_err(io)?;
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

/// Serves XML-RPC calls on `listener` until `stop` is set (one thread per
/// connection; connections are closed after one call).
pub fn serve(listener: TcpListener, handler: Arc<Handler>, stop: Arc<AtomicBool>) {
    // Non-blocking accept so that `stop` is seen.
    if listener.set_nonblocking(true).is_err() {
        return;
    }
    while !stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, _)) => {
                let h = handler.clone();
                std::thread::spawn(move || {
                    let _ = stream.set_nonblocking(false);
                    let _ = stream.set_read_timeout(Some(Duration::from_secs(5)));
                    let Ok(w) = stream.try_clone() else { return };
                    let mut r = BufReader::new(stream);
                    if let Ok((_, body)) = read_http(&mut r) {
                        let reply = match parse_call(&body) {
                            Ok((m, p)) => h(&m, &p),
                            Err(e) => Value::Array(vec![
                                Value::Int(-1),
                                Value::Str(format!("malformed call: {e}")),
                                Value::Int(0),
                            ]),
                        };
                        let body = encode_response(&reply);
                        let resp = format!(
                            "HTTP/1.1 200 OK\r\nContent-Type: text/xml\r\nConnection: close\r\nContent-Length: {}\r\n\r\n{body}",
                            body.len()
                        );
                        let mut w = w;
                        let _ = w.write_all(resp.as_bytes());
                    }
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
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
