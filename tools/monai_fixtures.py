#!/usr/bin/env python3
"""Writes the MONAI parity fixtures for crates/mocomp-unet (run once by hand, not in CI).

    python3 -m venv venv && venv/bin/pip install torch==2.15.0 monai==1.6.1 safetensors numpy
    venv/bin/python tools/monai_fixtures.py crates/mocomp-unet/tests/fixtures

For each network: random weights (MONAI's own initialisation, then every PReLU slope and
bias drawn at random so a wrongly mapped key cannot hide), a random input batch, and
MONAI's output in eval mode. The Rust test loads the weights with MONAI's key names and
checks max |rust - monai| <= 1e-4.
"""
import sys
from pathlib import Path

import monai
import torch
from monai.networks.nets import UNet
from safetensors.torch import save_file


def net(channels, strides, num_res_units):
    return UNet(
        spatial_dims=2,
        in_channels=1,
        out_channels=4,
        channels=channels,
        strides=strides,
        kernel_size=3,
        up_kernel_size=3,
        num_res_units=num_res_units,
    )


def randomise(model, gen):
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("adn.A.weight"):
                p.copy_(torch.rand(p.shape, generator=gen) * 0.5)
            elif name.endswith(".bias"):
                p.copy_((torch.rand(p.shape, generator=gen) - 0.5) * 0.2)


def main(out_dir: Path):
    out_dir.mkdir(parents=True, exist_ok=True)
    cases = [
        # The paper's Table I network (num_res_units defaults to 0 in MONAI).
        ("table1", (16, 32, 64, 128, 256, 512), (2, 2, 2, 2, 2), 0, (2, 1, 64, 96), "safetensors"),
        # A residual-unit network shaped like the authors' checkpoint, smaller.
        ("res2", (4, 8, 16, 32), (2, 2, 2), 2, (2, 1, 48, 40), "pth"),
    ]
    for name, channels, strides, res, shape, fmt in cases:
        torch.manual_seed(7)
        gen = torch.Generator().manual_seed(11)
        model = net(channels, strides, res)
        randomise(model, gen)
        model.eval()
        x = torch.rand(shape, generator=gen) * 255.0  # raw 8-bit intensities, as the authors feed
        with torch.no_grad():
            y = model(x)
        sd = {k: v.contiguous() for k, v in model.state_dict().items()}
        if fmt == "pth":
            torch.save(sd, out_dir / f"{name}.pth")
        else:
            save_file(sd, str(out_dir / f"{name}.safetensors"))
        save_file({"input": x.contiguous(), "output": y.contiguous()}, str(out_dir / f"{name}_io.safetensors"))
        n = sum(p.numel() for p in model.parameters())
        print(f"{name}: {len(sd)} tensors, {n} parameters, input {tuple(x.shape)}, "
              f"output {tuple(y.shape)}, |y| max {y.abs().max().item():.3f} (MONAI {monai.__version__}, torch {torch.__version__})")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "crates/mocomp-unet/tests/fixtures"))
