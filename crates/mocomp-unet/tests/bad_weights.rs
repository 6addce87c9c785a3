//! Bad weights and bad input get errors naming the tensor or file.

use std::path::PathBuf;

use mocomp_core::{BScan, LabelMap};
use mocomp_unet::{
    read_state_dict, InferenceMode, RawTensor, Unet, UnetConfig, UnetError, UnetSegmenter,
};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("mocomp-unet-{}-{name}", std::process::id()))
}

#[test]
fn a_shape_mismatch_names_the_tensor() {
    let sd = read_state_dict(&fixture("table1.safetensors")).unwrap();
    let mut cfg = UnetConfig::table1();
    cfg.channels[5] = 1024;
    let e = Unet::from_state_dict(&cfg, &sd, &mocomp_unet::cpu()).unwrap_err();
    let m = e.to_string();
    assert!(matches!(e, UnetError::Shape { .. }), "{m}");
    // The deepest up layer reads the bottom's 512 (file) or 1024 channels.
    assert!(
        m.contains("`model.1.submodule.1.submodule.1.submodule.1.submodule.2.conv.weight`"),
        "{m}"
    );
    assert!(
        m.contains("[768, 128, 3, 3]") && m.contains("[1280, 128, 3, 3]"),
        "{m}"
    );
}

#[test]
fn the_wrong_architecture_names_a_missing_key() {
    let sd = read_state_dict(&fixture("table1.safetensors")).unwrap();
    let e = Unet::from_state_dict(&UnetConfig::authors(), &sd, &mocomp_unet::cpu()).unwrap_err();
    assert!(
        matches!(e, UnetError::MissingKey(ref k) if k == "model.0.conv.unit0.conv.weight"),
        "{e}"
    );
}

#[test]
fn an_unknown_key_is_rejected() {
    let mut sd = read_state_dict(&fixture("table1.safetensors")).unwrap();
    sd.insert(
        "model.9.extra.weight".into(),
        RawTensor {
            shape: vec![1],
            data: vec![0.0],
        },
    );
    let e = Unet::from_state_dict(&UnetConfig::table1(), &sd, &mocomp_unet::cpu()).unwrap_err();
    assert!(
        e.to_string().contains("unknown key `model.9.extra.weight`"),
        "{e}"
    );
}

#[test]
fn a_non_finite_weight_is_rejected() {
    let mut sd = read_state_dict(&fixture("table1.safetensors")).unwrap();
    sd.get_mut("model.0.conv.bias").unwrap().data[3] = f32::NAN;
    let e = Unet::from_state_dict(&UnetConfig::table1(), &sd, &mocomp_unet::cpu()).unwrap_err();
    assert!(e.to_string().contains("model.0.conv.bias"), "{e}");
}

#[test]
fn truncated_and_garbage_files_name_the_file() {
    for src in ["table1.safetensors", "res2.pth"] {
        let bytes = std::fs::read(fixture(src)).unwrap();
        let p = tmp(&format!("cut-{src}"));
        std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_state_dict(&p).unwrap_err().to_string();
        assert!(e.contains(&p.display().to_string()), "{e}");
        let _ = std::fs::remove_file(&p);
    }
    let p = tmp("garbage.safetensors");
    std::fs::write(&p, b"this is not a weights file at all").unwrap();
    let e = read_state_dict(&p).unwrap_err().to_string();
    assert!(e.contains("garbage.safetensors"), "{e}");
    let _ = std::fs::remove_file(&p);
    let e = read_state_dict(&tmp("missing.pth"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.pth"), "{e}");
}

#[test]
fn mismatched_images_and_buffers_are_input_errors() {
    let cfg = UnetConfig {
        channels: vec![4, 8],
        strides: vec![2],
        ..UnetConfig::table1()
    };
    let net = Unet::new(&cfg, &mocomp_unet::cpu()).unwrap();
    let mut seg = UnetSegmenter::new(net, cfg, InferenceMode::Full).unwrap();
    let imgs = vec![BScan::zeros(40, 64), BScan::zeros(40, 60)];
    let mut out = vec![LabelMap::zeros(40, 64), LabelMap::zeros(40, 60)];
    let e = seg.segment_bscans(&imgs, &mut out).unwrap_err().to_string();
    assert!(e.contains("B-scan 1 is 40x60"), "{e}");
    let imgs = vec![BScan::zeros(40, 64)];
    let mut out = vec![LabelMap::zeros(41, 64)];
    let e = seg.segment_bscans(&imgs, &mut out).unwrap_err().to_string();
    assert!(e.contains("label map 0"), "{e}");
    // Odd sizes are padded, not rejected: 40 x 63 works in full mode.
    let imgs = vec![BScan::zeros(40, 63)];
    let mut out = vec![LabelMap::zeros(40, 63)];
    seg.segment_bscans(&imgs, &mut out).unwrap();
}

#[test]
fn bad_real_time_settings_are_rejected() {
    let cfg = UnetConfig::table1();
    let net = Unet::new(&cfg, &mocomp_unet::cpu()).unwrap();
    let e = UnetSegmenter::new(
        net,
        cfg,
        InferenceMode::Realtime {
            band_rows: 300,
            rows_above: 96,
            decimate: 8,
            refine_tip: true,
            refine_ilm: true,
        },
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("multiple of 32"), "{e}");
}

#[test]
fn weights_in_memory_read_as_from_their_file_and_pth_bytes_are_refused() {
    let path = fixture("table1.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let from_file = read_state_dict(&path).unwrap();
    let from_bytes = mocomp_unet::state_dict_from_bytes(&bytes, "embedded").unwrap();
    assert_eq!(from_file, from_bytes);
    let e = mocomp_unet::state_dict_from_bytes(b"PK\x03\x04 not really", "embedded").unwrap_err();
    assert!(e.to_string().contains("embedded"), "{e}");
    let e = mocomp_unet::state_dict_from_bytes(b"garbage!", "embedded").unwrap_err();
    assert!(e.to_string().contains("embedded"), "{e}");
}
