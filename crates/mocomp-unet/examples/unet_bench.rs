//! Forward-pass timings of a MONAI UNet on this CPU, at the shapes the
//! issue compares with PyTorch (5x1x320x256 ~45 ms, 5x1x1024x1024 ~1020 ms
//! for the Table I net on the same 2-core machine type).
//!
//! `cargo run --release -p mocomp-unet --example unet_bench [table1|authors] [REPS]`

use std::time::Instant;

use burn::tensor::{Tensor, TensorData};
use mocomp_unet::{Unet, UnetConfig};

fn main() {
    let arch = std::env::args().nth(1).unwrap_or_else(|| "table1".into());
    let reps: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let cfg = UnetConfig::preset(&arch).expect("architecture");
    let device = mocomp_unet::cpu();
    device.seed(1);
    let net = Unet::new(&cfg, &device).expect("net");
    println!("{arch}: {} parameters", net.num_params());
    for (n, h, w) in [(5, 352, 64), (5, 320, 256), (5, 1024, 1024)] {
        let data: Vec<f32> = (0..n * h * w).map(|i| ((i * 7919) % 255) as f32).collect();
        let mut times = Vec::new();
        let r = if h >= 1024 { reps.min(3) } else { reps };
        for _ in 0..r + 1 {
            let x = Tensor::<4>::from_data(TensorData::new(data.clone(), [n, 1, h, w]), &device);
            let t0 = Instant::now();
            let y = net.forward(x);
            let v = y.into_data().try_into_vec::<f32>().expect("logits");
            std::hint::black_box(v);
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        times.remove(0); // warm-up
        times.sort_by(|a, b| a.total_cmp(b));
        println!(
            "forward {n}x1x{h}x{w}: median {:.1} ms, min {:.1} ms over {r} runs",
            times[times.len() / 2],
            times[0]
        );
    }
}
