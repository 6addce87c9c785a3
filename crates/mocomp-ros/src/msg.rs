//! The ROS 1 messages mocomp speaks, with ROS 1 serialisation. MD5 sums are
//! ROS's own (read with `rosmsg md5` / the Debian `python3-*-msgs` modules);
//! definitions are the standard ones without comments, in the concatenated
//! form TCPROS headers and MCAP `ros1msg` schemas carry.

use crate::RosError;

/// A ROS 1 message type.
pub trait RosMessage: Sized + Send + 'static {
    /// `package/Name`.
    const TYPE: &'static str;
    const MD5: &'static str;
    /// Full definition, dependencies appended.
    const DEFINITION: &'static str;
    /// Largest serialised message a subscriber accepts (a bigger TCPROS
    /// frame closes the connection, counted): a cap on what a peer can make
    /// us allocate. Images pass their own cap from the configured geometry.
    const MAX_BYTES: usize = 64 << 10;
    /// Appends the serialised message to `out`.
    fn encode(&self, out: &mut Vec<u8>);
    /// Parses a serialised message.
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError>;
    /// Parses a whole buffer (trailing bytes are an error).
    fn from_bytes(buf: &[u8]) -> Result<Self, RosError> {
        let mut r = Reader {
            buf,
            pos: 0,
            ty: Self::TYPE,
        };
        let m = Self::decode(&mut r)?;
        if r.pos != buf.len() {
            return Err(r.err(format!("{} trailing bytes", buf.len() - r.pos)));
        }
        Ok(m)
    }
    /// Serialises into a fresh buffer.
    fn to_bytes(&self) -> Vec<u8> {
        let mut v = Vec::new();
        self.encode(&mut v);
        v
    }
}

/// A cursor over a serialised message.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    ty: &'static str,
}

impl<'a> Reader<'a> {
    fn err(&self, what: String) -> RosError {
        RosError::Decode { ty: self.ty, what }
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8], RosError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(e) => {
                let s = &self.buf[self.pos..e];
                self.pos = e;
                Ok(s)
            }
            None => Err(self.err(format!(
                "needs {n} bytes at offset {}, message has {}",
                self.pos,
                self.buf.len()
            ))),
        }
    }
    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }
    pub fn u8(&mut self) -> Result<u8, RosError> {
        Ok(self.take(1)?[0])
    }
    pub fn u32(&mut self) -> Result<u32, RosError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    pub fn f64(&mut self) -> Result<f64, RosError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(f64::from_le_bytes(a))
    }
    pub fn bytes(&mut self) -> Result<&'a [u8], RosError> {
        let n = self.u32()? as usize;
        self.take(n)
    }
    pub fn string(&mut self) -> Result<String, RosError> {
        let b = self.bytes()?;
        String::from_utf8(b.to_vec()).map_err(|_| self.err("string is not UTF-8".into()))
    }
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}
fn put_f64(out: &mut Vec<u8>, v: f64) {
    out.extend_from_slice(&v.to_le_bytes());
}
fn put_bytes(out: &mut Vec<u8>, v: &[u8]) {
    put_u32(out, v.len() as u32);
    out.extend_from_slice(v);
}

macro_rules! header_def {
    () => {
        "uint32 seq\ntime stamp\nstring frame_id\n"
    };
}
macro_rules! vector3_def {
    () => {
        "float64 x\nfloat64 y\nfloat64 z\n"
    };
}
macro_rules! quaternion_def {
    () => {
        "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
    };
}

/// A ROS time stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    pub sec: u32,
    pub nsec: u32,
}

impl Time {
    /// From seconds (negative and non-finite clamp to zero).
    pub fn from_s(t_s: f64) -> Self {
        if !(t_s.is_finite() && t_s > 0.0) {
            return Time::default();
        }
        let sec = t_s.floor();
        let mut nsec = ((t_s - sec) * 1e9).round() as u64;
        let mut sec = sec as u64;
        if nsec >= 1_000_000_000 {
            sec += 1;
            nsec -= 1_000_000_000;
        }
        Time {
            sec: sec.min(u32::MAX as u64) as u32,
            nsec: nsec as u32,
        }
    }
    pub fn as_s(&self) -> f64 {
        self.sec as f64 + self.nsec as f64 * 1e-9
    }
    /// Nanoseconds since the epoch (MCAP log times).
    pub fn as_ns(&self) -> u64 {
        self.sec as u64 * 1_000_000_000 + self.nsec as u64
    }
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub seq: u32,
    pub stamp: Time,
    pub frame_id: String,
}

impl Header {
    fn encode(&self, out: &mut Vec<u8>) {
        put_u32(out, self.seq);
        put_u32(out, self.stamp.sec);
        put_u32(out, self.stamp.nsec);
        put_bytes(out, self.frame_id.as_bytes());
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Header {
            seq: r.u32()?,
            stamp: Time {
                sec: r.u32()?,
                nsec: r.u32()?,
            },
            frame_id: r.string()?,
        })
    }
}

/// `geometry_msgs/Vector3` (also used for `Point`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Vector3 {
    fn put(&self, out: &mut Vec<u8>) {
        put_f64(out, self.x);
        put_f64(out, self.y);
        put_f64(out, self.z);
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Vector3 {
            x: r.f64()?,
            y: r.f64()?,
            z: r.f64()?,
        })
    }
}

impl RosMessage for Vector3 {
    const TYPE: &'static str = "geometry_msgs/Vector3";
    const MD5: &'static str = "4a842b65f413084dc2b10fb484ea7f17";
    const DEFINITION: &'static str = vector3_def!();
    fn encode(&self, out: &mut Vec<u8>) {
        self.put(out)
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Vector3::get(r)
    }
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

impl Quaternion {
    fn put(&self, out: &mut Vec<u8>) {
        for v in [self.x, self.y, self.z, self.w] {
            put_f64(out, v);
        }
    }
    fn get(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Quaternion {
            x: r.f64()?,
            y: r.f64()?,
            z: r.f64()?,
            w: r.f64()?,
        })
    }
}

/// `geometry_msgs/Transform` (the authors' `/eye_robot/FrameEE`, mm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Transform {
    pub translation: Vector3,
    pub rotation: Quaternion,
}

impl RosMessage for Transform {
    const TYPE: &'static str = "geometry_msgs/Transform";
    const MD5: &'static str = "ac9eff44abf714214112b05d54a3cf9b";
    const DEFINITION: &'static str = concat!(
        "Vector3 translation\nQuaternion rotation\n",
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Vector3\n",
        vector3_def!(),
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Quaternion\n",
        quaternion_def!()
    );
    fn encode(&self, out: &mut Vec<u8>) {
        self.translation.put(out);
        self.rotation.put(out);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Transform {
            translation: Vector3::get(r)?,
            rotation: Quaternion::get(r)?,
        })
    }
}

/// `geometry_msgs/TwistStamped` (CRTK `servo_cv`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TwistStamped {
    pub header: Header,
    pub linear: Vector3,
    pub angular: Vector3,
}

impl RosMessage for TwistStamped {
    const TYPE: &'static str = "geometry_msgs/TwistStamped";
    const MD5: &'static str = "98d34b0043a2093cf9d9345ab6eef12e";
    const DEFINITION: &'static str = concat!(
        "Header header\nTwist twist\n",
        "\n================================================================================\nMSG: ",
        "std_msgs/Header\n",
        header_def!(),
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Twist\nVector3  linear\nVector3  angular\n",
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Vector3\n",
        vector3_def!()
    );
    fn encode(&self, out: &mut Vec<u8>) {
        self.header.encode(out);
        self.linear.put(out);
        self.angular.put(out);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(TwistStamped {
            header: Header::decode(r)?,
            linear: Vector3::get(r)?,
            angular: Vector3::get(r)?,
        })
    }
}

/// `geometry_msgs/PoseStamped` (CRTK `measured_cp`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseStamped {
    pub header: Header,
    pub position: Vector3,
    pub orientation: Quaternion,
}

impl RosMessage for PoseStamped {
    const TYPE: &'static str = "geometry_msgs/PoseStamped";
    const MD5: &'static str = "d3812c3cbc69362b77dc0b19b345f8f5";
    const DEFINITION: &'static str = concat!(
        "Header header\nPose pose\n",
        "\n================================================================================\nMSG: ",
        "std_msgs/Header\n",
        header_def!(),
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Pose\nPoint position\nQuaternion orientation\n",
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Point\n",
        vector3_def!(),
        "\n================================================================================\nMSG: ",
        "geometry_msgs/Quaternion\n",
        quaternion_def!()
    );
    fn encode(&self, out: &mut Vec<u8>) {
        self.header.encode(out);
        self.position.put(out);
        self.orientation.put(out);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(PoseStamped {
            header: Header::decode(r)?,
            position: Vector3::get(r)?,
            orientation: Quaternion::get(r)?,
        })
    }
}

/// `sensor_msgs/Image`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Image {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: Vec<u8>,
}

impl RosMessage for Image {
    const TYPE: &'static str = "sensor_msgs/Image";
    const MAX_BYTES: usize = crate::tcpros::MAX_FRAME_BYTES;
    const MD5: &'static str = "060021388200f6f0f447d0fcd9c64743";
    const DEFINITION: &'static str = concat!(
        "Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
        "\n================================================================================\nMSG: ",
        "std_msgs/Header\n",
        header_def!()
    );
    fn encode(&self, out: &mut Vec<u8>) {
        self.header.encode(out);
        put_u32(out, self.height);
        put_u32(out, self.width);
        put_bytes(out, self.encoding.as_bytes());
        out.push(self.is_bigendian);
        put_u32(out, self.step);
        put_bytes(out, &self.data);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Image {
            header: Header::decode(r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()?,
            step: r.u32()?,
            data: r.bytes()?.to_vec(),
        })
    }
}

/// `std_msgs/Float64`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Float64 {
    pub data: f64,
}

impl RosMessage for Float64 {
    const TYPE: &'static str = "std_msgs/Float64";
    const MD5: &'static str = "fdb28210bfa9d7c91146260178d9a584";
    const DEFINITION: &'static str = "float64 data\n";
    fn encode(&self, out: &mut Vec<u8>) {
        put_f64(out, self.data)
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Float64 { data: r.f64()? })
    }
}

/// `std_msgs/Bool`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Bool {
    pub data: bool,
}

impl RosMessage for Bool {
    const TYPE: &'static str = "std_msgs/Bool";
    const MD5: &'static str = "8b94c1b53db61fb6aed406028ad6332a";
    const DEFINITION: &'static str = "bool data\n";
    fn encode(&self, out: &mut Vec<u8>) {
        out.push(self.data as u8)
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(Bool { data: r.u8()? != 0 })
    }
}

/// `std_msgs/String`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RosString {
    pub data: String,
}

impl RosMessage for RosString {
    const TYPE: &'static str = "std_msgs/String";
    const MD5: &'static str = "992ce8a1687cec8c8bd883ec73ca41d1";
    const DEFINITION: &'static str = "string data\n";
    fn encode(&self, out: &mut Vec<u8>) {
        put_bytes(out, self.data.as_bytes())
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        Ok(RosString { data: r.string()? })
    }
}

/// `rosgraph_msgs/Log`: what a node says on `/rosout`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Log {
    pub header: Header,
    /// 1 debug, 2 info, 4 warn, 8 error, 16 fatal.
    pub level: u8,
    pub name: String,
    pub msg: String,
    pub file: String,
    pub function: String,
    pub line: u32,
    pub topics: Vec<String>,
}

impl Log {
    pub const DEBUG: u8 = 1;
    pub const INFO: u8 = 2;
    pub const WARN: u8 = 4;
    pub const ERROR: u8 = 8;
    pub const FATAL: u8 = 16;
}

impl RosMessage for Log {
    const TYPE: &'static str = "rosgraph_msgs/Log";
    const MD5: &'static str = "acffd30cd6b6de30f120938c17c593fb";
    const DEFINITION: &'static str = concat!(
        "byte DEBUG=1\nbyte INFO=2\nbyte WARN=4\nbyte ERROR=8\nbyte FATAL=16\n",
        "Header header\nbyte level\nstring name\nstring msg\nstring file\nstring function\nuint32 line\nstring[] topics\n",
        "\n================================================================================\nMSG: std_msgs/Header\n",
        header_def!()
    );
    fn encode(&self, out: &mut Vec<u8>) {
        self.header.encode(out);
        out.push(self.level);
        for s in [&self.name, &self.msg, &self.file, &self.function] {
            put_bytes(out, s.as_bytes());
        }
        put_u32(out, self.line);
        put_u32(out, self.topics.len() as u32);
        for t in &self.topics {
            put_bytes(out, t.as_bytes());
        }
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, RosError> {
        let header = Header::decode(r)?;
        let level = r.u8()?;
        let (name, msg, file, function) = (r.string()?, r.string()?, r.string()?, r.string()?);
        let line = r.u32()?;
        let n = r.u32()? as usize;
        // Each string takes at least its 4-byte length: no count can ask
        // for more than the message holds.
        let mut topics = Vec::with_capacity(n.min(r.remaining() / 4));
        for _ in 0..n {
            topics.push(r.string()?);
        }
        Ok(Log {
            header,
            level,
            name,
            msg,
            file,
            function,
            line,
            topics,
        })
    }
}

/// The separator between a definition and its dependencies (spelled out in
/// the `concat!`s above, which cannot use a constant).
pub const DEFINITION_SEPARATOR: &str =
    "\n================================================================================\nMSG: ";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_truncation() {
        let img = Image {
            header: Header {
                seq: 7,
                stamp: Time::from_s(12.5),
                frame_id: "oct".into(),
            },
            height: 2,
            width: 3,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 3,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        let b = img.to_bytes();
        assert_eq!(Image::from_bytes(&b).unwrap(), img);
        for cut in [0, 5, b.len() - 1] {
            let e = Image::from_bytes(&b[..cut]).unwrap_err().to_string();
            assert!(e.contains("sensor_msgs/Image"), "{e}");
        }
        let t = Transform {
            translation: Vector3 {
                x: 1.0,
                y: -2.0,
                z: 3.5,
            },
            rotation: Quaternion::default(),
        };
        assert_eq!(Transform::from_bytes(&t.to_bytes()).unwrap(), t);
        assert_eq!(t.to_bytes().len(), 56);
        let v = Vector3 {
            x: 0.0,
            y: 0.0,
            z: -0.08,
        };
        assert_eq!(Vector3::from_bytes(&v.to_bytes()).unwrap(), v);
        assert!(Vector3::from_bytes(&[0u8; 25]).is_err());
        let log = Log {
            level: Log::WARN,
            name: "/mocomp".into(),
            msg: "pose stopped arriving".into(),
            topics: vec!["/rosout".into(), "/x".into()],
            line: 3,
            ..Log::default()
        };
        let b = log.to_bytes();
        assert_eq!(Log::from_bytes(&b).unwrap(), log);
        // A topic count far beyond the bytes is an error, not an allocation.
        let mut bad = b[..b.len() - 4 - 4 - 7 - 4 - 2].to_vec();
        bad.extend_from_slice(&u32::MAX.to_le_bytes());
        assert!(Log::from_bytes(&bad).is_err());
    }

    #[test]
    fn time_conversions() {
        assert_eq!(Time::from_s(1.999_999_999_9), Time { sec: 2, nsec: 0 });
        assert_eq!(Time::from_s(f64::NAN), Time::default());
        assert_eq!(Time::from_s(3.25).as_ns(), 3_250_000_000);
    }

    #[test]
    fn definitions_use_the_standard_separator() {
        assert!(Transform::DEFINITION.contains(DEFINITION_SEPARATOR));
        assert!(Image::DEFINITION.starts_with("Header header\n"));
    }
}
