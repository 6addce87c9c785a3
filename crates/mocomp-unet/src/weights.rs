//! MONAI state dicts: read from PyTorch `.pth` (zip) or safetensors, write
//! safetensors, with MONAI's own key names (`model.0.conv.weight`,
//! `model.1.submodule.0.conv.unit0.adn.A.weight`, ...), so a net trained in
//! MONAI loads here and ours loads in MONAI with `load_state_dict`.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use burn::module::Param;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::{Device, Tensor, TensorData};

use crate::net::{Adn, ConvUnit, DownBlock, Unet, UnetConfig, UpBlock};
use crate::UnetError;

/// One tensor of a state dict, as f32, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A state dict: MONAI key -> tensor, sorted by key.
pub type StateDict = BTreeMap<String, RawTensor>;

/// Reads a state dict from `.pth` (PyTorch zip or legacy pickle) or
/// `.safetensors`, chosen by the file's first bytes, not its name.
pub fn read_state_dict(path: &Path) -> Result<StateDict, UnetError> {
    let file = |m: String| UnetError::Weights {
        file: path.display().to_string(),
        msg: m,
    };
    let bytes = std::fs::read(path).map_err(|e| file(e.to_string()))?;
    if bytes.len() < 8 {
        return Err(file(format!(
            "only {} bytes: not a weights file",
            bytes.len()
        )));
    }
    if bytes.starts_with(b"PK") || bytes[0] == 0x80 {
        read_pth(path).map_err(file)
    } else {
        read_safetensors(&bytes).map_err(file)
    }
}

/// Reads a safetensors state dict from memory (weights embedded in a
/// binary); `name` says where the bytes came from in errors. PyTorch `.pth`
/// needs a file ([`read_state_dict`]).
pub fn state_dict_from_bytes(bytes: &[u8], name: &str) -> Result<StateDict, UnetError> {
    let err = |m: String| UnetError::Weights {
        file: name.to_string(),
        msg: m,
    };
    if bytes.starts_with(b"PK") || bytes.first() == Some(&0x80) {
        return Err(err(
            "PyTorch .pth weights load from a file only; convert them to safetensors".into(),
        ));
    }
    read_safetensors(bytes).map_err(err)
}

fn read_pth(path: &Path) -> Result<StateDict, String> {
    let reader = pytorch_reader::PytorchReader::new(path).map_err(|e| e.to_string())?;
    let mut out = StateDict::new();
    for (name, t) in reader.tensors() {
        let bytes = t.read().map_err(|e| e.to_string())?;
        let data = match t.dtype() {
            pytorch_reader::DType::F32 => bytes
                .chunks_exact(4)
                .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            pytorch_reader::DType::F64 => bytes
                .chunks_exact(8)
                .map(|c| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(c);
                    f64::from_ne_bytes(a) as f32
                })
                .collect(),
            other => return Err(format!("tensor `{name}` has dtype {other:?}; expected f32")),
        };
        out.insert(
            name.clone(),
            RawTensor {
                shape: t.shape().to_vec(),
                data,
            },
        );
    }
    Ok(out)
}

fn read_safetensors(bytes: &[u8]) -> Result<StateDict, String> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| format!("not a safetensors or PyTorch file: {e}"))?;
    let mut out = StateDict::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(format!(
                "tensor `{name}` has dtype {:?}; expected F32",
                view.dtype()
            ));
        }
        let data = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        out.insert(
            name,
            RawTensor {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    Ok(out)
}

/// Serialises a state dict as safetensors (little-endian f32), with
/// optional string metadata.
pub fn safetensors_bytes(
    sd: &StateDict,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<Vec<u8>, UnetError> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = sd
        .iter()
        .map(|(k, t)| {
            let b = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (k.clone(), b, t.shape.clone())
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
        .iter()
        .map(|(k, b, s)| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)
                .map(|v| (k.clone(), v))
                .map_err(|e| UnetError::Config(format!("tensor `{k}`: {e}")))
        })
        .collect::<Result<_, _>>()?;
    safetensors::tensor::serialize(views, metadata)
        .map_err(|e| UnetError::Config(format!("safetensors: {e}")))
}

/// A parameter slot the key walker visits.
enum Slot<'a> {
    W4(&'a mut Param<Tensor<4>>),
    W1(&'a mut Param<Tensor<1>>),
}

/// Visits every parameter with its MONAI key, in a fixed order.
fn walk(net: &mut Unet, f: &mut dyn FnMut(String, Slot<'_>)) {
    let n = net.down.len();
    for level in 0..n {
        // Level `level` lives at "model." + "1.submodule." * level.
        let prefix = format!("model.{}", "1.submodule.".repeat(level));
        walk_down(&mut net.down[level], &format!("{prefix}0"), f);
        walk_up(&mut net.up[level], &format!("{prefix}2"), f);
    }
    let bottom = format!("model.{}1.submodule", "1.submodule.".repeat(n - 1));
    walk_down(&mut net.bottom, &bottom, f);
}

fn walk_conv(c: &mut Conv2d, p: &str, f: &mut dyn FnMut(String, Slot<'_>)) {
    f(format!("{p}.weight"), Slot::W4(&mut c.weight));
    if let Some(b) = c.bias.as_mut() {
        f(format!("{p}.bias"), Slot::W1(b));
    }
}

fn walk_tconv(c: &mut ConvTranspose2d, p: &str, f: &mut dyn FnMut(String, Slot<'_>)) {
    f(format!("{p}.weight"), Slot::W4(&mut c.weight));
    if let Some(b) = c.bias.as_mut() {
        f(format!("{p}.bias"), Slot::W1(b));
    }
}

fn walk_adn(a: &mut Option<Adn>, p: &str, f: &mut dyn FnMut(String, Slot<'_>)) {
    if let Some(a) = a.as_mut() {
        f(format!("{p}.adn.A.weight"), Slot::W1(&mut a.act.alpha));
    }
}

fn walk_unit(u: &mut ConvUnit, p: &str, f: &mut dyn FnMut(String, Slot<'_>)) {
    walk_conv(&mut u.conv, &format!("{p}.conv"), f);
    walk_adn(&mut u.adn, p, f);
}

fn walk_down(b: &mut DownBlock, p: &str, f: &mut dyn FnMut(String, Slot<'_>)) {
    if !b.residual_add {
        // A plain MONAI `Convolution`.
        walk_unit(&mut b.units[0], p, f);
        return;
    }
    for (i, u) in b.units.iter_mut().enumerate() {
        walk_unit(u, &format!("{p}.conv.unit{i}"), f);
    }
    if let Some(r) = b.residual.as_mut() {
        walk_conv(r, &format!("{p}.residual"), f);
    }
}

fn walk_up(b: &mut UpBlock, p: &str, f: &mut dyn FnMut(String, Slot<'_>)) {
    // With a residual unit MONAI wraps the pair in a Sequential (`.0`, `.1`).
    let tp = if b.ru.is_some() {
        format!("{p}.0")
    } else {
        p.to_string()
    };
    walk_tconv(&mut b.tconv, &format!("{tp}.conv"), f);
    walk_adn(&mut b.adn, &tp, f);
    if let Some(r) = b.ru.as_mut() {
        walk_down(r, &format!("{p}.1"), f);
    }
}

impl Unet {
    /// Builds the net for `cfg` and fills it from a MONAI state dict. Every
    /// key must be present with the right shape and no key may be left
    /// over; errors name the tensor.
    pub fn from_state_dict(
        cfg: &UnetConfig,
        sd: &StateDict,
        device: &Device,
    ) -> Result<Self, UnetError> {
        let mut net = Unet::new(cfg, device)?;
        let mut used = BTreeSet::new();
        let mut err: Option<UnetError> = None;
        walk(&mut net, &mut |key, slot| {
            if err.is_some() {
                return;
            }
            let Some(t) = sd.get(&key) else {
                err = Some(UnetError::MissingKey(key));
                return;
            };
            let want: Vec<usize> = match &slot {
                Slot::W4(p) => p.shape().to_vec(),
                Slot::W1(p) => p.shape().to_vec(),
            };
            if t.shape != want || t.data.len() != want.iter().product::<usize>() {
                err = Some(UnetError::Shape {
                    key,
                    expected: want,
                    got: t.shape.clone(),
                });
                return;
            }
            if let Some(bad) = t.data.iter().find(|v| !v.is_finite()) {
                err = Some(UnetError::NonFinite { key, value: *bad });
                return;
            }
            let data = TensorData::new(t.data.clone(), t.shape.clone());
            match slot {
                Slot::W4(p) => *p = Param::from_tensor(Tensor::from_data(data, device)),
                Slot::W1(p) => *p = Param::from_tensor(Tensor::from_data(data, device)),
            }
            used.insert(key);
        });
        if let Some(e) = err {
            return Err(e);
        }
        if let Some(extra) = sd.keys().find(|k| !used.contains(*k)) {
            return Err(UnetError::UnknownKey(extra.clone()));
        }
        Ok(net)
    }

    /// The net's parameters as a MONAI state dict.
    pub fn to_state_dict(&self) -> StateDict {
        let mut net = self.clone();
        let mut out = StateDict::new();
        walk(&mut net, &mut |key, slot| {
            let (shape, data) = match slot {
                Slot::W4(p) => {
                    let t = p.val();
                    (t.shape().to_vec(), t.into_data())
                }
                Slot::W1(p) => {
                    let t = p.val();
                    (t.shape().to_vec(), t.into_data())
                }
            };
            let data = data
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap_or_default();
            out.insert(key, RawTensor { shape, data });
        });
        out
    }

    /// Number of scalar parameters.
    pub fn num_params(&self) -> usize {
        self.to_state_dict().values().map(|t| t.data.len()).sum()
    }
}

/// A read-only view of one parameter.
pub enum ParamRef<'a> {
    W4(&'a Param<Tensor<4>>),
    W1(&'a Param<Tensor<1>>),
}

/// Visits every parameter with its MONAI key (clones share the tensors, so
/// gradients of `net`'s parameters can be looked up on the views).
pub fn for_each_param(net: &Unet, f: &mut dyn FnMut(String, ParamRef<'_>)) {
    let mut n = net.clone();
    walk(&mut n, &mut |k, s| match s {
        Slot::W4(p) => f(k, ParamRef::W4(p)),
        Slot::W1(p) => f(k, ParamRef::W1(p)),
    });
}
