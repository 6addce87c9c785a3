//! TCPROS framing: a connection header (length-prefixed `key=value` fields)
//! followed by length-prefixed serialised messages, all little-endian.

use crate::RosError;
use std::io::{Read, Write};

/// Largest frame we accept (a 1024 x 1000 mono16 B-scan is 2 MB).
pub const MAX_FRAME_BYTES: usize = 64 << 20;

/// Encodes a connection header.
pub fn encode_header(fields: &[(&str, &str)]) -> Vec<u8> {
    let mut body = Vec::new();
    for (k, v) in fields {
        let f = format!("{k}={v}");
        body.extend_from_slice(&(f.len() as u32).to_le_bytes());
        body.extend_from_slice(f.as_bytes());
    }
    let mut out = (body.len() as u32).to_le_bytes().to_vec();
    out.extend_from_slice(&body);
    out
}

/// Decodes the body of a connection header (without its length prefix).
pub fn decode_header(body: &[u8]) -> Result<Vec<(String, String)>, RosError> {
    let mut out = Vec::new();
    let mut i = 0usize;
    while i < body.len() {
        if i + 4 > body.len() {
            return Err(RosError::Header("field length cut short".into()));
        }
        let n = u32::from_le_bytes([body[i], body[i + 1], body[i + 2], body[i + 3]]) as usize;
        i += 4;
        let Some(f) = body.get(i..i + n) else {
            return Err(RosError::Header(format!(
                "field of {n} bytes runs past the header"
            )));
        };
        i += n;
        let f = String::from_utf8_lossy(f);
        let Some((k, v)) = f.split_once('=') else {
            return Err(RosError::Header(format!("field `{f}` has no `=`")));
        };
        out.push((k.to_string(), v.to_string()));
    }
    Ok(out)
}

/// The value of `key` in a decoded header.
pub fn field<'a>(h: &'a [(String, String)], key: &str) -> Option<&'a str> {
    h.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
}

/// Largest connection header we accept.
pub const MAX_HEADER_BYTES: usize = 1 << 20;

/// Why a frame was not read.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The peer closed the connection between frames.
    #[error("connection closed")]
    Closed,
    /// The peer closed (or the socket failed) part-way through a frame.
    #[error("frame of {declared} bytes cut short: {source}")]
    Truncated {
        declared: usize,
        #[source]
        source: std::io::Error,
    },
    /// The declared length is over the cap: nothing is allocated, and the
    /// stream cannot be resynchronised.
    #[error("frame of {declared} bytes over the cap of {max}")]
    Oversized { declared: usize, max: usize },
    #[error("{0}")]
    Io(#[source] std::io::Error),
}

/// Reads one length-prefixed frame of at most `max` bytes into `buf`
/// (resized to fit; its capacity is reused).
pub fn read_frame(r: &mut impl Read, buf: &mut Vec<u8>, max: usize) -> Result<(), FrameError> {
    let mut len = [0u8; 4];
    if let Err(e) = r.read_exact(&mut len) {
        return Err(match e.kind() {
            std::io::ErrorKind::UnexpectedEof => FrameError::Closed,
            _ => FrameError::Io(e),
        });
    }
    let n = u32::from_le_bytes(len) as usize;
    if n > max {
        return Err(FrameError::Oversized { declared: n, max });
    }
    buf.resize(n, 0);
    r.read_exact(buf).map_err(|source| FrameError::Truncated {
        declared: n,
        source,
    })
}

/// Writes one length-prefixed frame.
pub fn write_frame(w: &mut impl Write, body: &[u8]) -> std::io::Result<()> {
    w.write_all(&(body.len() as u32).to_le_bytes())?;
    w.write_all(body)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trip_and_errors() {
        let h = encode_header(&[("topic", "/oct_b_scan"), ("md5sum", "*"), ("x", "a=b")]);
        let n = u32::from_le_bytes([h[0], h[1], h[2], h[3]]) as usize;
        assert_eq!(n, h.len() - 4);
        let d = decode_header(&h[4..]).unwrap();
        assert_eq!(field(&d, "topic"), Some("/oct_b_scan"));
        assert_eq!(field(&d, "x"), Some("a=b"));
        assert!(decode_header(&h[4..h.len() - 2]).is_err());
        assert!(decode_header(&[1, 0, 0, 0, b'x']).is_err());
        let mut big = Vec::new();
        big.extend_from_slice(&(u32::MAX).to_le_bytes());
        assert!(matches!(
            read_frame(&mut big.as_slice(), &mut Vec::new(), MAX_FRAME_BYTES),
            Err(FrameError::Oversized { .. })
        ));
        let mut cut = 10u32.to_le_bytes().to_vec();
        cut.extend_from_slice(b"abc");
        assert!(matches!(
            read_frame(&mut cut.as_slice(), &mut Vec::new(), 100),
            Err(FrameError::Truncated { declared: 10, .. })
        ));
        assert!(matches!(
            read_frame(&mut [].as_slice(), &mut Vec::new(), 100),
            Err(FrameError::Closed)
        ));
        let mut ok = 3u32.to_le_bytes().to_vec();
        ok.extend_from_slice(b"abc");
        let mut buf = Vec::new();
        read_frame(&mut ok.as_slice(), &mut buf, 3).unwrap();
        assert_eq!(buf, b"abc");
    }
}
