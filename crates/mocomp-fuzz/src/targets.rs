//! The fuzz targets: what each feeds, its seed corpus (built from valid
//! encodings), and the checks beyond "does not panic".

use mocomp_core::BScan;
use mocomp_ros::msg::{
    Bool, Float64, Header, Image, Log, PoseStamped, Quaternion, RosString, Time, Transform,
    TwistStamped, Vector3,
};
use mocomp_ros::tcpros::{self, FrameError};
use mocomp_ros::xmlrpc::{self, s, HttpLimits, Value};
use mocomp_ros::RosMessage;
use std::io::Cursor;

mod files;
pub use files::recording;
use files::{
    experiment_run, experiment_seeds, mcap_run, mcap_seeds, node_run, node_seeds, TOML_TOKENS,
};

/// One fuzz target.
#[derive(Clone, Copy)]
pub struct Target {
    pub name: &'static str,
    /// What the input is fed to.
    pub feeds: &'static str,
    /// The input is text: token-level mutations apply.
    pub text: bool,
    /// Run in a child process when one is available (the parser can make
    /// an allocation fail, which aborts rather than panics).
    pub isolate: bool,
    /// Tokens the mutator inserts.
    pub dictionary: &'static [&'static str],
    /// The seed corpus.
    pub seeds: fn() -> Vec<Vec<u8>>,
    /// Runs one input: its outcome class (`ok` or the error, see
    /// [`crate::class_of`]). A panic is a crash.
    pub run: fn(&[u8]) -> String,
}

/// Every target, in the order `--target all` runs them.
pub fn targets() -> Vec<Target> {
    vec![
        Target {
            name: "xmlrpc",
            feeds: "xmlrpc::parse_call and parse_response (then ros_result), re-encoded and re-parsed",
            text: true,
            isolate: false,
            dictionary: XML_TOKENS,
            seeds: xmlrpc_seeds,
            run: xmlrpc_run,
        },
        Target {
            name: "http",
            feeds: "xmlrpc::read_http with the server and client caps, then parse_call / parse_response on the body",
            text: true,
            isolate: false,
            dictionary: HTTP_TOKENS,
            seeds: http_seeds,
            run: http_run,
        },
        Target {
            name: "tcpros",
            feeds: "a subscriber's stream: tcpros::read_frame (header cap), decode_header, then read_frame (the type's cap) and the message decoder the header's `type` names",
            text: false,
            isolate: false,
            dictionary: &[],
            seeds: tcpros_seeds,
            run: tcpros_run,
        },
        msg_target::<Image>("msg-image", msg_image_seeds),
        msg_target::<Transform>("msg-transform", msg_transform_seeds),
        msg_target::<Vector3>("msg-vector3", msg_vector3_seeds),
        msg_target::<TwistStamped>("msg-twist-stamped", msg_twist_seeds),
        msg_target::<PoseStamped>("msg-pose-stamped", msg_pose_seeds),
        msg_target::<Float64>("msg-float64", msg_float64_seeds),
        msg_target::<RosString>("msg-string", msg_string_seeds),
        msg_target::<Log>("msg-log", msg_log_seeds),
        Target {
            name: "msg-bool",
            feeds: "RosMessage::from_bytes of std_msgs/Bool; a decoded value re-encodes to 0 or 1 (any non-zero byte is true, as rospy reads it)",
            text: false,
            isolate: false,
            dictionary: &[],
            seeds: msg_bool_seeds,
            run: msg_bool_run,
        },
        Target {
            name: "bscan-image",
            feeds: "Image::from_bytes, Image::to_gray8 (mono16 shift from the header's seq), BScan::from_row_major and mocomp_record::image_to_bscan",
            text: false,
            isolate: false,
            dictionary: &[],
            seeds: msg_image_seeds,
            run: bscan_run,
        },
        Target {
            name: "experiment-config",
            feeds: "ExperimentConfig::from_toml (extends, validate); an accepted config's to_toml must parse again",
            text: true,
            isolate: false,
            dictionary: TOML_TOKENS,
            seeds: experiment_seeds,
            run: experiment_run,
        },
        Target {
            name: "node-config",
            feeds: "NodeConfig::from_toml and validate (the node's hardware file)",
            text: true,
            isolate: false,
            dictionary: TOML_TOKENS,
            seeds: node_seeds,
            run: node_run,
        },
        Target {
            name: "mcap",
            feeds: "mocomp_record::open, Recording::info and Recording::read on the bytes as a file",
            text: false,
            isolate: true,
            dictionary: &[],
            seeds: mcap_seeds,
            run: mcap_run,
        },
    ]
}

fn ok_or_class<T, E: std::fmt::Display>(r: &Result<T, E>) -> String {
    match r {
        Ok(_) => "ok".into(),
        Err(e) => crate::class_of(&e.to_string()),
    }
}

// ---------------------------------------------------------------- XML-RPC

const XML_TOKENS: &[&str] = &[
    "<value>",
    "</value>",
    "<array>",
    "</array>",
    "<data>",
    "</data>",
    "<array><data>",
    "</data></array>",
    "<struct>",
    "</struct>",
    "<member>",
    "</member>",
    "<name>",
    "</name>",
    "<param>",
    "</param>",
    "<params>",
    "</params>",
    "<params/>",
    "<i4>",
    "</i4>",
    "<int>",
    "<i8>",
    "<double>",
    "</double>",
    "<boolean>",
    "<string>",
    "</string>",
    "<string/>",
    "<nil/>",
    "<array/>",
    "<struct/>",
    "<value/>",
    "<fault>",
    "<methodResponse>",
    "<methodCall>",
    "<methodName>",
    "</methodName>",
    "<?xml version=\"1.0\"?>",
    "<!-- c -->",
    "<!--",
    "<?",
    "&lt;",
    "&gt;",
    "&amp;",
    "&quot;",
    "&apos;",
    "<",
    ">",
    "/>",
    "</",
];

fn ros_values() -> Vec<Value> {
    vec![
        Value::Array(vec![
            Value::Int(1),
            s("ok"),
            Value::Array(vec![
                Value::Array(vec![
                    s("/oct_b_scan"),
                    Value::Array(vec![s("/oct"), s("/bag")]),
                ]),
                Value::Array(vec![s("/rosout"), Value::Array(vec![s("/mocomp")])]),
            ]),
        ]),
        Value::Array(vec![
            Value::Int(1),
            s(""),
            Value::Array(vec![s("TCPROS"), s("127.0.0.1"), Value::Int(40123)]),
        ]),
        Value::Struct(vec![
            ("mono16_shift".into(), Value::Int(4)),
            ("z_sign".into(), Value::Double(-1.0)),
            ("crtk".into(), Value::Bool(true)),
            (
                "nested".into(),
                Value::Struct(vec![("a <&> b".into(), Value::Array(vec![]))]),
            ),
        ]),
        Value::Array(vec![Value::Int(-1), s("no such parameter"), Value::Int(0)]),
        Value::Double(1e-300),
        Value::Bool(false),
        s("http://127.0.0.1:11311/"),
    ]
}

fn xmlrpc_seeds() -> Vec<Vec<u8>> {
    let mut out: Vec<String> = vec![
        xmlrpc::encode_call(
            "registerSubscriber",
            &[
                s("/mocomp"),
                s("/oct_b_scan"),
                s("sensor_msgs/Image"),
                s("http://127.0.0.1:40000/"),
            ],
        ),
        xmlrpc::encode_call(
            "publisherUpdate",
            &[
                s("/master"),
                s("/oct_b_scan"),
                Value::Array(vec![s("http://a:1/"), s("http://b:2/")]),
            ],
        ),
        xmlrpc::encode_call(
            "requestTopic",
            &[
                s("/mocomp"),
                s("/topic"),
                Value::Array(vec![Value::Array(vec![s("TCPROS")])]),
            ],
        ),
        xmlrpc::encode_call("getPid", &[s("/rosnode")]),
        xmlrpc::encode_call("shutdown", &[]),
        xmlrpc::encode_call("setParam", &[s("/x"), s("/p"), ros_values()[2].clone()]),
    ];
    for v in ros_values() {
        out.push(xmlrpc::encode_response(&v));
    }
    // What other implementations send: pretty-printed, untyped strings,
    // <int>, <nil/>, comments, a fault.
    out.push(
        "<?xml version=\"1.0\"?>\n<methodResponse>\n  <params>\n    <param>\n      <value><array><data>\n        <value><int>1</int></value>\n        <value>untyped</value>\n        <value><nil/></value>\n      </data></array></value>\n    </param>\n  </params>\n</methodResponse>\n".into(),
    );
    out.push(
        "<?xml version='1.0'?><!-- c --><methodResponse><fault><value><struct><member><name>faultCode</name><value><i4>1</i4></value></member><member><name>faultString</name><value><string>boom</string></value></member></struct></value></fault></methodResponse>".into(),
    );
    out.push("<methodCall><methodName>system.multicall</methodName><params><param><value><array><data><value><struct><member><name>methodName</name><value>getPid</value></member><member><name>params</name><value><array><data/></array></value></member></struct></value></data></array></value></param></params></methodCall>".into());
    out.into_iter().map(String::into_bytes).collect()
}

/// The canonical form of parsed parameters (doubles compare by their text,
/// so NaN equals itself).
fn canonical(params: &[Value]) -> String {
    xmlrpc::encode_call("m", params)
}

fn xmlrpc_text(text: &str) -> String {
    let call = xmlrpc::parse_call(text);
    if let Ok((name, params)) = &call {
        let again = xmlrpc::parse_call(&xmlrpc::encode_call(name, params))
            .unwrap_or_else(|e| panic!("re-encoded call does not parse: {e}"));
        assert_eq!(&again.0, name, "method name changed on a round trip");
        assert_eq!(
            canonical(&again.1),
            canonical(params),
            "parameters changed on a round trip"
        );
    }
    let resp = xmlrpc::parse_response(text);
    let mut class = format!("call {} / response ", ok_or_class(&call));
    match resp {
        Ok(Ok(v)) => {
            let again = xmlrpc::parse_response(&xmlrpc::encode_response(&v))
                .unwrap_or_else(|e| panic!("re-encoded response does not parse: {e}"))
                .unwrap_or_else(|e| panic!("re-encoded response is a fault: {e}"));
            assert_eq!(
                canonical(std::slice::from_ref(&again)),
                canonical(std::slice::from_ref(&v)),
                "response changed on a round trip"
            );
            class.push_str("ok / ros_result ");
            class.push_str(&ok_or_class(&v.ros_result("fuzz")));
        }
        Ok(Err(fault)) => {
            class.push_str("fault ");
            class.push_str(&crate::class_of(&fault));
        }
        Err(e) => class.push_str(&crate::class_of(&e)),
    }
    class
}

fn xmlrpc_run(b: &[u8]) -> String {
    xmlrpc_text(&String::from_utf8_lossy(b))
}

// ---------------------------------------------------------------- HTTP

const HTTP_TOKENS: &[&str] = &[
    "\r\n",
    "\r\n\r\n",
    "Content-Length: ",
    "content-length:",
    "Content-Length: 18446744073709551616\r\n",
    "Content-Length: -1\r\n",
    "Content-Length: 16777216\r\n",
    "Content-Length: 1048577\r\n",
    "Transfer-Encoding: chunked\r\n",
    "Host: x\r\n",
    ": ",
    "POST /RPC2 HTTP/1.1\r\n",
    "HTTP/1.0 200 OK\r\n",
    "<value>",
    "</value>",
];

fn http_message(first: &str, body: &str) -> String {
    format!(
        "{first}\r\nHost: 127.0.0.1:11311\r\nUser-Agent: mocomp\r\nContent-Type: text/xml\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
}

fn http_seeds() -> Vec<Vec<u8>> {
    let call = xmlrpc::encode_call("getPid", &[s("/rosnode")]);
    let resp = xmlrpc::encode_response(&ros_values()[1]);
    vec![
        http_message("POST /RPC2 HTTP/1.1", &call),
        http_message("HTTP/1.1 200 OK", &resp),
        // No Content-Length: the body runs to the end.
        format!("HTTP/1.0 200 OK\nServer: BaseHTTP/0.3 Python/2.7\n\n{resp}"),
        format!(
            "POST / HTTP/1.0\r\ncontent-length:{}\r\n\r\n{call}",
            call.len()
        ),
    ]
    .into_iter()
    .map(String::into_bytes)
    .collect()
}

fn http_run(b: &[u8]) -> String {
    let mut class = String::new();
    for limits in [HttpLimits::SERVER, HttpLimits::CLIENT] {
        let r = xmlrpc::read_http(&mut Cursor::new(b), limits);
        match &r {
            Ok((first, body)) => {
                assert!(
                    body.len() <= limits.max_body * 3,
                    "body of {} bytes over the cap",
                    body.len()
                );
                assert!(first.len() <= limits.max_line * 3);
                class.push_str("ok: ");
                class.push_str(&xmlrpc_text(body));
            }
            Err(e) => class.push_str(&crate::class_of(&e.to_string())),
        }
        class.push_str(" | ");
    }
    class
}

// ---------------------------------------------------------------- TCPROS

fn sub_header<T: RosMessage>() -> Vec<u8> {
    tcpros::encode_header(&[
        ("callerid", "/oct"),
        ("topic", "/oct_b_scan"),
        ("md5sum", T::MD5),
        ("type", T::TYPE),
        ("message_definition", T::DEFINITION),
        ("latching", "0"),
    ])
}

fn framed(msgs: &[Vec<u8>]) -> Vec<u8> {
    let mut out = Vec::new();
    for m in msgs {
        tcpros::write_frame(&mut out, m).expect("write to a Vec");
    }
    out
}

fn tcpros_seeds() -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let imgs: Vec<Vec<u8>> = image_samples().iter().map(|i| i.to_bytes()).collect();
    let mut s = sub_header::<Image>();
    s.extend(framed(&imgs));
    out.push(s);
    let mut s = sub_header::<PoseStamped>();
    s.extend(framed(&[pose().to_bytes(), pose().to_bytes()]));
    out.push(s);
    let mut s = sub_header::<Transform>();
    s.extend(framed(&[transform().to_bytes()]));
    out.push(s);
    let mut s = sub_header::<TwistStamped>();
    s.extend(framed(&[twist().to_bytes()]));
    out.push(s);
    let mut s = sub_header::<Log>();
    s.extend(framed(&[log().to_bytes()]));
    out.push(s);
    let mut s = sub_header::<Float64>();
    s.extend(framed(&[Float64 { data: 2.5 }.to_bytes()]));
    out.push(s);
    // A publisher's refusal, and the `*` md5 of rostopic.
    out.push(tcpros::encode_header(&[("error", "topic type mismatch")]));
    out.push(tcpros::encode_header(&[
        ("md5sum", "*"),
        ("type", "*"),
        ("callerid", "/rostopic"),
    ]));
    out
}

fn decode_frames<T: RosMessage>(r: &mut Cursor<&[u8]>, class: &mut String) {
    let mut buf = Vec::new();
    let mut n = 0;
    loop {
        match tcpros::read_frame(r, &mut buf, T::MAX_BYTES) {
            Ok(()) => {
                assert!(buf.len() <= T::MAX_BYTES, "frame over the cap");
                match T::from_bytes(&buf) {
                    Ok(m) => assert_eq!(m.to_bytes(), buf, "{} round trip", T::TYPE),
                    Err(e) => {
                        if n < 4 {
                            class.push_str(&crate::class_of(&e.to_string()));
                            class.push(';');
                        }
                    }
                }
                n += 1;
            }
            Err(e) => {
                let k = match e {
                    FrameError::Closed => "closed",
                    FrameError::Truncated { .. } => "truncated",
                    FrameError::Oversized { .. } => "oversized",
                    FrameError::Io(_) => "io",
                };
                class.push_str(&format!(" {} frames, {k}", n.min(4)));
                return;
            }
        }
    }
}

fn tcpros_run(b: &[u8]) -> String {
    let mut r = Cursor::new(b);
    let mut buf = Vec::new();
    if let Err(e) = tcpros::read_frame(&mut r, &mut buf, tcpros::MAX_HEADER_BYTES) {
        return format!("header frame: {}", crate::class_of(&e.to_string()));
    }
    let h = match tcpros::decode_header(&buf) {
        Ok(h) => h,
        Err(e) => return crate::class_of(&e.to_string()),
    };
    let fields: Vec<(&str, &str)> = h.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    let again = tcpros::encode_header(&fields);
    assert_eq!(
        tcpros::decode_header(&again[4..]).expect("re-encoded header decodes"),
        h,
        "header round trip"
    );
    if let Some(e) = tcpros::field(&h, "error") {
        return format!("refused {}", e.len().min(1));
    }
    let ty = tcpros::field(&h, "type").unwrap_or("");
    let mut class = format!("type {} ", ty.len().min(1));
    match ty {
        t if t == PoseStamped::TYPE => decode_frames::<PoseStamped>(&mut r, &mut class),
        t if t == Transform::TYPE => decode_frames::<Transform>(&mut r, &mut class),
        t if t == TwistStamped::TYPE => decode_frames::<TwistStamped>(&mut r, &mut class),
        t if t == Log::TYPE => decode_frames::<Log>(&mut r, &mut class),
        t if t == Bool::TYPE => decode_frames::<Bool>(&mut r, &mut class),
        t if t == Float64::TYPE => decode_frames::<Float64>(&mut r, &mut class),
        t if t == RosString::TYPE => decode_frames::<RosString>(&mut r, &mut class),
        t if t == Vector3::TYPE => decode_frames::<Vector3>(&mut r, &mut class),
        _ => decode_frames::<Image>(&mut r, &mut class),
    }
    class
}

// ---------------------------------------------------------------- messages

fn header(seq: u32, frame: &str) -> Header {
    Header {
        seq,
        stamp: Time {
            sec: 1_700_000_000,
            nsec: 999_999_999,
        },
        frame_id: frame.into(),
    }
}

fn image_samples() -> Vec<Image> {
    let base = |enc: &str, w: u32, h: u32, bpp: u32, pad: u32, be: u8| {
        let step = w * bpp + pad;
        Image {
            header: header(8, "oct"),
            height: h,
            width: w,
            encoding: enc.into(),
            is_bigendian: be,
            step,
            data: (0..step * h).map(|i| (i * 37 % 251) as u8).collect(),
        }
    };
    let mut f32c1 = base("32FC1", 3, 2, 4, 0, 0);
    let vals = [0.0f32, 0.5, 1.0, -1.0, f32::NAN, 2.0];
    f32c1.data = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
    vec![
        Image::mono8(1, 1.5, "oct", 4, 3, (0..12).collect()),
        base("mono8", 5, 2, 1, 3, 0),
        base("8UC1", 2, 2, 1, 0, 0),
        base("mono16", 3, 2, 2, 0, 0),
        base("mono16", 3, 2, 2, 2, 1),
        base("16UC1", 2, 3, 2, 0, 0),
        f32c1,
        base("32FC1", 2, 2, 4, 4, 1),
        base("rgb8", 2, 2, 3, 0, 0),
    ]
}

fn transform() -> Transform {
    Transform {
        translation: Vector3 {
            x: 1.0,
            y: -2.5,
            z: 1e-3,
        },
        rotation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.6,
            w: 0.8,
        },
    }
}

fn pose() -> PoseStamped {
    PoseStamped {
        header: header(3, "world"),
        position: transform().translation,
        orientation: transform().rotation,
    }
}

fn twist() -> TwistStamped {
    TwistStamped {
        header: header(4, "tip"),
        linear: Vector3 {
            x: 0.1,
            y: 0.0,
            z: -0.2,
        },
        angular: Vector3::default(),
    }
}

fn log() -> Log {
    Log {
        header: header(9, ""),
        level: Log::WARN,
        name: "/mocomp".into(),
        msg: "stale data: B5-scan dropped (é)".into(),
        file: "node.rs".into(),
        function: "on_image".into(),
        line: 478,
        topics: vec!["/oct_b_scan".into(), "/rosout".into()],
    }
}

fn msg_target<T: RosMessage>(name: &'static str, seeds: fn() -> Vec<Vec<u8>>) -> Target {
    Target {
        name,
        feeds: "RosMessage::from_bytes; a decoded message must re-encode to the same bytes",
        text: false,
        isolate: false,
        dictionary: &[],
        seeds,
        run: msg_run::<T>,
    }
}

fn msg_run<T: RosMessage>(b: &[u8]) -> String {
    let r = T::from_bytes(b);
    if let Ok(m) = &r {
        assert_eq!(m.to_bytes(), b, "{} round trip", T::TYPE);
    }
    ok_or_class(&r)
}

fn msg_image_seeds() -> Vec<Vec<u8>> {
    image_samples().iter().map(|i| i.to_bytes()).collect()
}
fn msg_transform_seeds() -> Vec<Vec<u8>> {
    vec![transform().to_bytes(), Transform::default().to_bytes()]
}
fn msg_vector3_seeds() -> Vec<Vec<u8>> {
    vec![transform().translation.to_bytes()]
}
fn msg_twist_seeds() -> Vec<Vec<u8>> {
    vec![twist().to_bytes(), TwistStamped::default().to_bytes()]
}
fn msg_pose_seeds() -> Vec<Vec<u8>> {
    vec![pose().to_bytes(), PoseStamped::default().to_bytes()]
}
fn msg_float64_seeds() -> Vec<Vec<u8>> {
    vec![Float64 { data: -0.25 }.to_bytes()]
}
fn msg_string_seeds() -> Vec<Vec<u8>> {
    vec![
        RosString {
            data: "engage".into(),
        }
        .to_bytes(),
        RosString::default().to_bytes(),
    ]
}
fn msg_bool_seeds() -> Vec<Vec<u8>> {
    vec![Bool { data: true }.to_bytes(), Bool::default().to_bytes()]
}
fn msg_bool_run(b: &[u8]) -> String {
    let r = Bool::from_bytes(b);
    if let Ok(m) = &r {
        assert_eq!(
            m.to_bytes(),
            vec![u8::from(b[0] != 0)],
            "std_msgs/Bool round trip"
        );
    }
    ok_or_class(&r)
}
fn msg_log_seeds() -> Vec<Vec<u8>> {
    vec![log().to_bytes(), Log::default().to_bytes()]
}

fn bscan_run(b: &[u8]) -> String {
    let img = match Image::from_bytes(b) {
        Ok(i) => i,
        Err(e) => return crate::class_of(&e.to_string()),
    };
    let shift = img.header.seq % 20;
    let px = match img.to_gray8(shift) {
        Ok(px) => px,
        Err(e) => return format!("to_gray8: {}", crate::class_of(&e.to_string())),
    };
    let (w, h) = (img.width as usize, img.height as usize);
    assert_eq!(
        px.len(),
        w * h,
        "to_gray8 returned the wrong number of pixels"
    );
    let b = BScan::from_row_major(w, h, &px);
    if let Ok(b) = &b {
        assert_eq!((b.a_scans(), b.rows()), (w, h));
    }
    // What a recording's reader does (mono16 shifted by 8).
    let via_record = mocomp_record::image_to_bscan(&img);
    if shift == 8 {
        match (&b, &via_record) {
            (Ok(b), Ok(r)) => assert_eq!(b, r),
            (Err(_), Err(_)) => {}
            _ => panic!("image_to_bscan and to_gray8 + from_row_major disagree"),
        }
    }
    format!("bscan {}", ok_or_class(&b))
}
