//! The UNet through the binary: train (tiny), model card, eval-segmenter,
//! segment, the closed loop, and bad weights answered with exit code 2.
#![cfg(feature = "unet")]

mod common;

use common::{mocomp, tmp};
use std::path::Path;
use std::process::Output;

fn ok(out: &Output) -> String {
    let so = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "stdout: {so}\nstderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    so
}

fn user_error(out: &Output, needle: &str) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {err}");
    assert!(err.contains(needle), "expected `{needle}` in: {err}");
    assert!(!err.contains("panicked"), "stderr: {err}");
}

fn fixture(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../mocomp-unet/tests/fixtures")
        .join(name)
        .to_string_lossy()
        .into_owned()
}

#[test]
fn train_writes_weights_and_a_card_that_eval_and_the_loop_use() {
    let d = tmp("unet-train");
    let w = d.join("tiny.safetensors");
    let ws = w.to_string_lossy().into_owned();
    let ck = d.join("ck").to_string_lossy().into_owned();
    let so = ok(&mocomp(&[
        "train",
        "--arch",
        "table1",
        "--scenes",
        "1",
        "--val-scenes",
        "1",
        "--epochs",
        "1",
        "--steps",
        "1",
        "--batch",
        "1",
        "--checkpoint",
        &ck,
        "--out",
        &ws,
    ]));
    assert!(so.contains("epoch  1:"), "{so}");
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("tiny.json")).unwrap()).unwrap();
    assert_eq!(card["architecture"]["channels"][5], 512);
    assert!(card["command"]
        .as_str()
        .unwrap()
        .contains("train --arch table1"));
    assert_eq!(card["validation"].as_array().unwrap().len(), 1);
    // The card tells eval-segmenter the architecture.
    let so = ok(&mocomp(&[
        "eval-segmenter",
        "--segmenter",
        "unet",
        "--model",
        &ws,
        "--scenes",
        "1",
    ]));
    assert!(so.contains("ILM surface: median"), "{so}");
    // And the loop runs with it (an untrained net: the supervisor copes).
    let out = d.join("run").to_string_lossy().into_owned();
    let so = ok(&mocomp(&[
        "run",
        "paper-fig4a",
        "--segmenter",
        "unet",
        "--model",
        &ws,
        "--duration",
        "2",
        "--controller",
        "predictive",
        "--quiet",
        "--out",
        &out,
    ]));
    assert!(so.contains("segmenter unet"), "{so}");
}

#[test]
fn monai_weights_without_a_card_need_an_architecture() {
    let w = fixture("table1.safetensors");
    user_error(
        &mocomp(&[
            "eval-segmenter",
            "--segmenter",
            "unet",
            "--model",
            &w,
            "--scenes",
            "1",
        ]),
        "pass --arch",
    );
    user_error(
        &mocomp(&[
            "eval-segmenter",
            "--segmenter",
            "unet",
            "--model",
            &w,
            "--arch",
            "authors",
            "--scenes",
            "1",
        ]),
        "tensor `model.0.conv.unit0.conv.weight` is missing",
    );
    user_error(
        &mocomp(&[
            "eval-segmenter",
            "--segmenter",
            "unet",
            "--model",
            "/nonexistent.pth",
            "--arch",
            "table1",
        ]),
        "/nonexistent.pth not found",
    );
    user_error(
        &mocomp(&[
            "eval-segmenter",
            "--segmenter",
            "unet",
            "--model",
            &w,
            "--arch",
            "resnet",
        ]),
        "unknown architecture `resnet`",
    );
    user_error(
        &mocomp(&["eval-segmenter", "--model", &w]),
        "apply to --segmenter unet only",
    );
}

#[test]
fn segment_reads_images_with_the_unet() {
    let d = tmp("unet-segment");
    let img = image::GrayImage::from_fn(1000, 1024, |x, y| {
        image::Luma([if y > 400 && y < 560 {
            180
        } else {
            (x % 7) as u8 * 3
        }])
    });
    let p = d.join("scan.png");
    img.save(&p).unwrap();
    let out = d.join("out").to_string_lossy().into_owned();
    let so = ok(&mocomp(&[
        "segment",
        p.to_str().unwrap(),
        "--segmenter",
        "unet",
        "--model",
        &fixture("table1.safetensors"),
        "--arch",
        "table1",
        "--out",
        &out,
    ]));
    assert!(so.contains("segmented 1 image"), "{so}");
    assert!(Path::new(&out).join("scan_overlay.png").is_file());
    assert!(Path::new(&out).join("scan.csv").is_file());
}

#[test]
fn train_reads_the_authors_dataset_layout() {
    let d = tmp("unet-supervisely");
    let (img_dir, ann_dir) = (d.join("sess1/img"), d.join("sess1/ann"));
    std::fs::create_dir_all(&img_dir).unwrap();
    std::fs::create_dir_all(&ann_dir).unwrap();
    for i in 0..2 {
        let ilm = 300 + 20 * i;
        let img = image::GrayImage::from_fn(1000, 1024, |_, y| {
            image::Luma([if y >= ilm && y < ilm + 140 { 170 } else { 25 }])
        });
        img.save(img_dir.join(format!("s{i}.jpg"))).unwrap();
        let ann = format!(
            r#"{{"description":"","tags":[],"size":{{"height":1024,"width":1000}},"objects":[
            {{"classTitle":"ilm","geometryType":"line","points":{{"exterior":[[0,{ilm}],[999,{ilm}]],"interior":[]}}}},
            {{"classTitle":"rpe","geometryType":"line","points":{{"exterior":[[0,{r}],[999,{r}]],"interior":[]}}}}]}}"#,
            r = ilm + 140
        );
        std::fs::write(ann_dir.join(format!("s{i}.jpg.json")), ann).unwrap();
    }
    let w = d.join("real.safetensors").to_string_lossy().into_owned();
    let ck = d.join("ck").to_string_lossy().into_owned();
    let so = ok(&mocomp(&[
        "train",
        "--data",
        d.to_str().unwrap(),
        "--epochs",
        "1",
        "--steps",
        "1",
        "--batch",
        "1",
        "--checkpoint",
        &ck,
        "--out",
        &w,
    ]));
    assert!(so.contains("epoch  1:"), "{so}");
    let card = std::fs::read_to_string(d.join("real.json")).unwrap();
    assert!(card.contains("1 train, 1 validation"), "{card}");
    // An annotation without its image is named.
    std::fs::write(ann_dir.join("lost.jpg.json"), "{}").unwrap();
    user_error(
        &mocomp(&[
            "train",
            "--data",
            d.to_str().unwrap(),
            "--epochs",
            "1",
            "--out",
            &w,
        ]),
        "has no image",
    );
}

/// The shipped model (models/unet-table1.safetensors + its card) on held-out
/// twin scenes meets the issue's targets: ILM and RPE median <= 1 row, p95
/// <= 3 rows, needle tip <= 3 rows.
#[test]
fn the_shipped_model_meets_its_targets() {
    let d = tmp("unet-shipped");
    let out = d.to_string_lossy().into_owned();
    let so = ok(&mocomp(&[
        "eval-segmenter",
        "--segmenter",
        "unet",
        "--scenes",
        "4",
        "--seed",
        "100",
        "--out",
        &out,
        "--overlays",
        "0",
    ]));
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("eval.json")).unwrap()).unwrap();
    let f = |a: &str, b: &str| e[a][b].as_f64().unwrap();
    assert!(f("ilm_rows", "median") <= 1.0, "{so}");
    assert!(f("rpe_rows", "median") <= 1.0, "{so}");
    assert!(f("ilm_rows", "p95") <= 3.0, "{so}");
    assert!(f("rpe_rows", "p95") <= 3.0, "{so}");
    assert!(f("tip_rows", "median") <= 3.0, "{so}");
    assert_eq!(e["tip_missing"], 0, "{so}");
}

/// The binary finds its model wherever it is copied: the copy built into it
/// (`MOCOMP_MODEL=builtin`, what an installed binary falls back to), then
/// a model placed next to it; a wrong `MOCOMP_MODEL_DIR` is an error naming
/// where it looked.
#[test]
fn a_copied_binary_runs_the_unet_from_anywhere() {
    let d = tmp("unet-anywhere");
    let bin = d.join("bin");
    std::fs::create_dir_all(&bin).unwrap();
    let exe = bin.join("mocomp");
    std::fs::copy(env!("CARGO_BIN_EXE_mocomp"), &exe).unwrap();
    let run = |vars: &[(&str, &str)]| {
        let mut c = std::process::Command::new(&exe);
        c.current_dir(&d)
            .env_remove("MOCOMP_MODEL")
            .env_remove("MOCOMP_MODEL_DIR")
            .args([
                "run",
                "paper-fig4a",
                "--segmenter",
                "unet",
                "--duration",
                "1",
                "--quiet",
                "--out",
                "out",
            ]);
        for (k, v) in vars {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    let o = run(&[("MOCOMP_MODEL", "builtin")]);
    let so = ok(&o);
    assert!(so.contains("segmenter unet"), "{so}");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("UNet model: the unet-table1.safetensors built into mocomp"),
        "{err}"
    );
    assert!(d.join("out/metrics.json").is_file());
    // A model next to the binary is found before the source tree's.
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    for f in ["unet-table1.safetensors", "unet-table1.json"] {
        std::fs::copy(models.join(f), bin.join(f)).unwrap();
    }
    let o = run(&[]);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    let beside = bin.join("unet-table1.safetensors");
    assert!(
        err.contains(&format!("UNet model: {}", beside.display())),
        "{err}"
    );
    let o = run(&[("MOCOMP_MODEL_DIR", "/nowhere")]);
    user_error(
        &o,
        "MOCOMP_MODEL_DIR=/nowhere: looked for /nowhere/unet-table1.safetensors",
    );
}
