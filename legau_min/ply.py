""".ply files of Gaussians in the layout of 3D Gaussian Splatting (Kerbl et al. 2023) and its viewers.

`save_ply` writes what `predict --ply` exports (the canonical-frame Gaussians of a prediction), `load_ply`
reads ours or a 3DGS trainer's. Degree-0 spherical harmonics only; extra channels (features) ride along as
feat_0, feat_1, ... properties that viewers ignore.
"""

from __future__ import annotations

import numpy as np
import torch

from .files import atomic_write

SH_C0 = 0.28209479177387814  # the degree-0 spherical harmonic, 1 / (2 sqrt(pi)): rgb = 0.5 + SH_C0 * f_dc
_PLY_FIELDS = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"]
_PLY_FIELDS += ["scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


def save_ply(path, means, quats, scales, opacities, colors) -> None:
    """Write Gaussians as a binary little-endian .ply in the layout of 3DGS (Kerbl et al.) and its viewers.

    means (N, 3); quats (N, 4) w-first (rot_0 = w; viewers normalise); scales (N, 3) linear (stored as logs,
    clamped at 1e-12 so that a zero scale stays finite); opacities (N,) in [0, 1] (stored as logits, clamped
    to [1e-7, 1 - 1e-7]); colors (N, C >= 3): RGB in [0, 1] stored as the SH DC term f_dc = (rgb - 0.5) /
    SH_C0, with no higher-order SH (f_rest_*); channels after the third (features) are stored as extra
    properties feat_0, feat_1, ..., which splat viewers ignore. Normals nx, ny, nz are 0.
    """
    arrays = [np.asarray(x.detach().cpu().double() if isinstance(x, torch.Tensor) else x, dtype=np.float64)
              for x in (means, quats, scales, opacities, colors)]  # fmt: skip
    means, quats, scales, opacities, colors = arrays
    N = len(means)
    expect = {"means": (means, (N, 3)), "quats": (quats, (N, 4)), "scales": (scales, (N, 3)),
              "opacities": (opacities, (N,))}  # fmt: skip
    for name, (x, shape) in expect.items():
        if x.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {x.shape}")
    if colors.ndim != 2 or colors.shape[0] != N or colors.shape[1] < 3:
        raise ValueError(f"colors must have shape ({N}, C) with C >= 3 (RGB first), got {colors.shape}")
    o = np.clip(opacities, 1e-7, 1 - 1e-7)
    columns = [means, np.zeros((N, 3)), (colors[:, :3] - 0.5) / SH_C0, np.log(o / (1 - o))[:, None]]
    columns += [np.log(np.maximum(scales, 1e-12)), quats, colors[:, 3:]]
    data = np.concatenate(columns, 1).astype("<f4")
    names = _PLY_FIELDS + [f"feat_{i}" for i in range(colors.shape[1] - 3)]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {N}"]
    header += [f"property float {n}" for n in names] + ["end_header"]
    with atomic_write(path) as f:  # a reader never sees half a file
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(data.tobytes())


def load_ply(path):
    """Read a 3DGS .ply (ours or a trainer's, float properties): (means, quats, scales, opacities, colors).

    Returns float32 tensors: means (N, 3), quats (N, 4) as stored, scales = exp(scale_*) (N, 3),
    opacities = sigmoid(opacity) (N,), colors (N, 3 + F) = 0.5 + SH_C0 f_dc, then any feat_* channels.
    Higher-order SH (f_rest_*) are ignored.
    """
    with open(path, "rb") as f:
        raw = f.read()
    head_end = raw.find(b"end_header\n")
    if not raw.startswith(b"ply\n") or head_end < 0:
        raise ValueError(f"{path} is not a .ply file (no 'ply' magic or no end_header)")
    header = raw[:head_end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary_little_endian .ply files are supported")
    n, names = None, []
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["element"] and n is not None:
            raise ValueError(f"{path}: only a single 'vertex' element is supported")
        elif parts[:1] == ["property"]:
            if parts[1] != "float":
                raise ValueError(f"{path}: property {parts[-1]} is {parts[1]}; a 3DGS .ply has float properties")
            names.append(parts[2])
    missing = [k for k in _PLY_FIELDS if k not in names and k not in ("nx", "ny", "nz")]
    if n is None or missing:
        raise ValueError(f"{path} is not a 3DGS .ply: missing {'the vertex element' if n is None else missing}")
    body = raw[head_end + len(b"end_header\n") :]
    if len(body) < 4 * n * len(names):
        raise ValueError(f"{path}: truncated .ply ({len(body)} bytes of vertex data, need {4 * n * len(names)})")
    rec = np.frombuffer(body[: 4 * n * len(names)], dtype="<f4").reshape(n, len(names))
    col = {k: rec[:, i] for i, k in enumerate(names)}

    def stack(keys):
        return torch.from_numpy(np.stack([col[k] for k in keys], 1).astype(np.float32))

    feats = sorted((k for k in names if k.startswith("feat_")), key=lambda k: int(k[5:]))
    rgb = 0.5 + SH_C0 * stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    colors = torch.cat([rgb, stack(feats)], 1) if feats else rgb
    return (stack(["x", "y", "z"]), stack(["rot_0", "rot_1", "rot_2", "rot_3"]),
            torch.exp(stack(["scale_0", "scale_1", "scale_2"])), torch.sigmoid(stack(["opacity"])[:, 0]), colors)  # fmt: skip
