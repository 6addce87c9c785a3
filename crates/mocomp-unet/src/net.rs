//! MONAI's `monai.networks.nets.UNet` (2D), layer for layer.
//!
//! MONAI builds the net recursively: each level is
//! `Sequential(down, SkipConnection(sub), up)`, the skip concatenating the
//! level's input to `sub`'s output (input first). Here the recursion is
//! unrolled into `down[level]`, `bottom`, `up[level]`; the forward pass
//! walks down, keeps each level's output, and walks back up. Layer sequence
//! and key names: `../shared/reference/dl-stack.md`.
//!
//! - down (no residual units): Conv kxk stride s pad (k-1)/2, InstanceNorm
//!   (affine off, eps 1e-5), Dropout(0), PReLU (one slope) — MONAI's "NDA".
//! - bottom: a down layer of stride 1.
//! - up: ConvTranspose kxk stride s, pad (k-1)/2, output padding s-k+2p, on
//!   the concatenation; then norm + PReLU, except the top level's, which is
//!   conv only when there are no residual units.
//! - with `num_res_units > 0` each down/bottom layer is a ResidualUnit of
//!   that many subunits (the first with the stride) plus a residual conv
//!   (kxk with the stride, 1x1 where the stride is 1, identity where nothing
//!   changes), and each up layer is followed by a one-subunit ResidualUnit
//!   whose last conv is conv only at the top.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::{InstanceNorm, InstanceNormConfig, PRelu, PReluConfig, PaddingConfig2d};
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::UnetError;

/// Architecture of a MONAI 2D UNet (the parameters MONAI's constructor takes
/// that change the weights; act = PReLU, norm = InstanceNorm, dropout 0 and
/// bias on are MONAI's defaults and fixed here).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    /// Feature channels per level, top first; one more entry than `strides`.
    pub channels: Vec<usize>,
    /// Down-sampling stride per level.
    pub strides: Vec<usize>,
    #[serde(default = "three")]
    pub kernel_size: usize,
    #[serde(default = "three")]
    pub up_kernel_size: usize,
    #[serde(default)]
    pub num_res_units: usize,
}

fn three() -> usize {
    3
}

impl UnetConfig {
    /// The paper's Table I: channels (16, 32, 64, 128, 256, 512), strides
    /// (2, 2, 2, 2, 2), kernel 3, MONAI defaults otherwise (no residual
    /// units); 2,652,158 parameters (`../shared/reference/authors-setup.md`).
    pub fn table1() -> Self {
        Self {
            in_channels: 1,
            out_channels: 4,
            channels: vec![16, 32, 64, 128, 256, 512],
            strides: vec![2, 2, 2, 2, 2],
            kernel_size: 3,
            up_kernel_size: 3,
            num_res_units: 0,
        }
    }

    /// The configuration of the authors' published checkpoint: channels
    /// (8, 16, 32, 64, 128), strides (2, 2, 2, 2), two residual units
    /// (`../shared/reference/authors-model/README.md`).
    pub fn authors() -> Self {
        Self {
            channels: vec![8, 16, 32, 64, 128],
            strides: vec![2, 2, 2, 2],
            num_res_units: 2,
            ..Self::table1()
        }
    }

    /// Named architectures for the command line.
    pub fn preset(name: &str) -> Result<Self, UnetError> {
        match name {
            "table1" => Ok(Self::table1()),
            "authors" => Ok(Self::authors()),
            other => Err(UnetError::Config(format!(
                "unknown architecture `{other}` (known: table1, authors)"
            ))),
        }
    }

    /// Checks the invariants MONAI asserts, with a message naming the field.
    pub fn validate(&self) -> Result<(), UnetError> {
        let bad = |m: String| Err(UnetError::Config(m));
        if self.in_channels == 0 || self.out_channels == 0 {
            return bad("in_channels and out_channels must be at least 1".into());
        }
        if self.channels.len() < 2 {
            return bad(format!(
                "channels needs at least 2 entries, got {:?}",
                self.channels
            ));
        }
        if self.strides.len() + 1 != self.channels.len() {
            return bad(format!(
                "strides needs one entry fewer than channels: {} channels, {} strides",
                self.channels.len(),
                self.strides.len()
            ));
        }
        if self.channels.contains(&0) || self.strides.contains(&0) {
            return bad("channels and strides must be positive".into());
        }
        for (name, k) in [
            ("kernel_size", self.kernel_size),
            ("up_kernel_size", self.up_kernel_size),
        ] {
            if k % 2 == 0 {
                return bad(format!("{name} must be odd, got {k}"));
            }
        }
        for &s in &self.strides {
            if out_padding(s, self.up_kernel_size).is_none() {
                return bad(format!(
                    "stride {s} with up_kernel_size {} has no valid output padding",
                    self.up_kernel_size
                ));
            }
        }
        Ok(())
    }

    /// Product of the strides: input height and width must be multiples of
    /// it so the skip connections line up.
    pub fn size_multiple(&self) -> usize {
        self.strides.iter().product()
    }
}

/// MONAI's `stride_minus_kernel_padding`: output padding of a transposed
/// conv with "same" padding.
fn out_padding(stride: usize, kernel: usize) -> Option<usize> {
    let p = (kernel - 1) / 2;
    (stride + 2 * p).checked_sub(kernel)
}

/// Norm + activation after a conv (MONAI's `adn`; dropout 0 is a no-op).
#[derive(Module, Debug)]
pub struct Adn {
    pub norm: InstanceNorm,
    pub act: PRelu,
}

impl Adn {
    fn new(ch: usize, device: &Device) -> Self {
        Self {
            norm: InstanceNormConfig::new(ch)
                .with_affine(false)
                .with_epsilon(1e-5)
                .init(device),
            act: PReluConfig::new().with_num_parameters(1).init(device),
        }
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        self.act.forward(self.norm.forward(x))
    }
}

/// MONAI `Convolution`: conv, then `adn` unless conv only.
#[derive(Module, Debug)]
pub struct ConvUnit {
    pub conv: Conv2d,
    pub adn: Option<Adn>,
}

impl ConvUnit {
    fn new(inc: usize, outc: usize, k: usize, s: usize, conv_only: bool, d: &Device) -> Self {
        Self {
            conv: conv2d(inc, outc, k, s, d),
            adn: (!conv_only).then(|| Adn::new(outc, d)),
        }
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self.conv.forward(x);
        match &self.adn {
            Some(a) => a.forward(y),
            None => y,
        }
    }
}

fn conv2d(inc: usize, outc: usize, k: usize, s: usize, d: &Device) -> Conv2d {
    Conv2dConfig::new([inc, outc], [k, k])
        .with_stride([s, s])
        .with_padding(PaddingConfig2d::Explicit(
            (k - 1) / 2,
            (k - 1) / 2,
            (k - 1) / 2,
            (k - 1) / 2,
        ))
        .with_bias(true)
        .init(d)
}

/// A down or bottom layer: one `Convolution`, or a MONAI `ResidualUnit`.
#[derive(Module, Debug)]
pub struct DownBlock {
    pub units: Vec<ConvUnit>,
    /// Residual conv; `None` with `residual_add` is MONAI's identity.
    pub residual: Option<Conv2d>,
    pub residual_add: bool,
}

impl DownBlock {
    fn new(
        inc: usize,
        outc: usize,
        k: usize,
        s: usize,
        subunits: usize,
        last_conv_only: bool,
        d: &Device,
    ) -> Self {
        if subunits == 0 {
            return Self {
                units: vec![ConvUnit::new(inc, outc, k, s, false, d)],
                residual: None,
                residual_add: false,
            };
        }
        let units = (0..subunits)
            .map(|i| {
                let (sin, ss) = if i == 0 { (inc, s) } else { (outc, 1) };
                ConvUnit::new(sin, outc, k, ss, last_conv_only && i + 1 == subunits, d)
            })
            .collect();
        let residual = (s != 1 || inc != outc).then(|| {
            let rk = if s == 1 { 1 } else { k };
            conv2d(inc, outc, rk, s, d)
        });
        Self {
            units,
            residual,
            residual_add: true,
        }
    }
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let res = if self.residual_add {
            Some(match &self.residual {
                Some(r) => r.forward(x.clone()),
                None => x.clone(),
            })
        } else {
            None
        };
        let mut y = x;
        for u in &self.units {
            y = u.forward(y);
        }
        match res {
            Some(r) => y + r,
            None => y,
        }
    }
}

/// An up layer: transposed conv (+ adn), then an optional residual unit.
#[derive(Module, Debug)]
pub struct UpBlock {
    pub tconv: ConvTranspose2d,
    pub adn: Option<Adn>,
    pub ru: Option<DownBlock>,
}

impl UpBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut y = self.tconv.forward(x);
        if let Some(a) = &self.adn {
            y = a.forward(y);
        }
        match &self.ru {
            Some(r) => r.forward(y),
            None => y,
        }
    }
}

/// The network. Input `[batch, in_channels, rows, cols]` (raw 8-bit
/// intensities as floats for the authors' models), output logits
/// `[batch, out_channels, rows, cols]`.
#[derive(Module, Debug)]
pub struct Unet {
    pub down: Vec<DownBlock>,
    pub bottom: DownBlock,
    pub up: Vec<UpBlock>,
}

impl Unet {
    /// A freshly initialised net (PyTorch's default initialisation; seed the
    /// device first for a reproducible one).
    pub fn new(cfg: &UnetConfig, d: &Device) -> Result<Self, UnetError> {
        cfg.validate()?;
        let (k, uk, r) = (cfg.kernel_size, cfg.up_kernel_size, cfg.num_res_units);
        let n = cfg.strides.len();
        let mut down = Vec::with_capacity(n);
        let mut up = Vec::with_capacity(n);
        for level in 0..n {
            let inc = if level == 0 {
                cfg.in_channels
            } else {
                cfg.channels[level - 1]
            };
            let c = cfg.channels[level];
            let s = cfg.strides[level];
            down.push(DownBlock::new(inc, c, k, s, r, false, d));
            let is_top = level == 0;
            let outc = if is_top {
                cfg.out_channels
            } else {
                cfg.channels[level - 1]
            };
            let upc = if level + 1 == n {
                c + cfg.channels[level + 1]
            } else {
                2 * c
            };
            let p = (uk - 1) / 2;
            let op = out_padding(s, uk).unwrap_or(0);
            let conv_only = is_top && r == 0;
            up.push(UpBlock {
                tconv: ConvTranspose2dConfig::new([upc, outc], [uk, uk])
                    .with_stride([s, s])
                    .with_padding([p, p])
                    .with_padding_out([op, op])
                    .with_bias(true)
                    .init(d),
                adn: (!conv_only).then(|| Adn::new(outc, d)),
                ru: (r > 0).then(|| DownBlock::new(outc, outc, k, 1, 1, is_top, d)),
            });
        }
        let bottom = DownBlock::new(cfg.channels[n - 1], cfg.channels[n], k, 1, r, false, d);
        Ok(Self { down, bottom, up })
    }

    /// Forward pass; rows and cols must be multiples of the stride product.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut skips = Vec::with_capacity(self.down.len());
        let mut h = x;
        for d in &self.down {
            h = d.forward(h);
            skips.push(h.clone());
        }
        h = self.bottom.forward(h);
        for (u, s) in self.up.iter().zip(skips).rev() {
            h = u.forward(Tensor::cat(vec![s, h], 1));
        }
        h
    }
}
