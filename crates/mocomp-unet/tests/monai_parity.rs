//! Numeric parity with real MONAI 1.6.1 / PyTorch 2.15 on random weights
//! (fixtures written by `tools/monai_fixtures.py`).

use std::path::PathBuf;

use burn::tensor::{Tensor, TensorData};
use mocomp_unet::{read_state_dict, Unet, UnetConfig};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn max_abs_diff(cfg: &UnetConfig, weights: &str, io: &str) -> (f32, usize) {
    let device = mocomp_unet::cpu();
    let sd = read_state_dict(&fixture(weights)).unwrap();
    let net = Unet::from_state_dict(cfg, &sd, &device).unwrap();
    let io = read_state_dict(&fixture(io)).unwrap();
    let (x, y) = (&io["input"], &io["output"]);
    let shape: [usize; 4] = x.shape.clone().try_into().unwrap();
    let out = net.forward(Tensor::<4>::from_data(
        TensorData::new(x.data.clone(), shape),
        &device,
    ));
    assert_eq!(out.shape().to_vec(), y.shape);
    let got = out.into_data().try_into_vec::<f32>().unwrap();
    let d = got
        .iter()
        .zip(&y.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    (d, net.num_params())
}

#[test]
fn table1_net_matches_monai() {
    let (d, n) = max_abs_diff(
        &UnetConfig::table1(),
        "table1.safetensors",
        "table1_io.safetensors",
    );
    println!("Table I net: {n} parameters, max |rust - monai| = {d:e}");
    assert_eq!(n, 2_652_158);
    assert!(d <= 1e-4, "max abs difference {d}");
}

#[test]
fn residual_unit_net_from_pth_matches_monai() {
    let cfg = UnetConfig {
        channels: vec![4, 8, 16, 32],
        strides: vec![2, 2, 2],
        num_res_units: 2,
        ..UnetConfig::table1()
    };
    let (d, n) = max_abs_diff(&cfg, "res2.pth", "res2_io.safetensors");
    println!("num_res_units=2 net (.pth): {n} parameters, max |rust - monai| = {d:e}");
    assert_eq!(n, 25_721);
    assert!(d <= 1e-4, "max abs difference {d}");
}
