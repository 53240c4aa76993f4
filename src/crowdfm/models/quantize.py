"""Int8 storage of a checkpoint's large weight tensors, so that weights of the sizes a paper specifies ship in a few MB.

Each floating tensor with at least `MIN_NUMEL` elements and two or more dimensions (the Linear and Conv weights;
biases, norms, codebooks and small layers stay float32) is stored as
- `name`: int8, q = round(W / s) with s = max |W[row]| / 127 per output row (dim 0), and
- `name + SCALE_SUFFIX`: float32 (rows,), the scales s,
so that W ~ q * s with |W - q * s| <= s / 2 elementwise. Loading (`crowdfm.models.checkpoint.load_weights`)
dequantizes transparently, so every model kind (flow, scorer, CrowdSurfer) reads such a file like a float one.

`crowdfm quantize-checkpoint SRC DST` writes the int8 copy of any checkpoint folder; its config.json keeps the
source's fields and adds `meta.quantized`: the scheme, the source's SHA-256 and the largest weight error.

torch's own quantization (torch.ao) converts modules to quantized kernels at run time; here only the storage is
int8 and inference stays float32 (the same code path, no new kernels), so it is written out in a few lines.
"""

from __future__ import annotations

import torch

SCALE_SUFFIX = ".int8_scale"
"""safetensors key suffix of the per-row scales of a quantized tensor"""
MIN_NUMEL = 65536
"""tensors smaller than this stay float32 (they weigh little and hold biases, codebooks, small heads)"""


def scheme(min_numel: int = MIN_NUMEL) -> str:
    """The storage scheme in words (recorded in the file's header and config.json)."""
    return f"int8, symmetric per output row, float32 scales; tensors with >= {min_numel} elements and >= 2 dims"


def _quantizable(value: torch.Tensor, min_numel: int) -> bool:
    return value.is_floating_point() and value.dim() >= 2 and value.numel() >= min_numel


def quantize_tensors(tensors: dict[str, torch.Tensor], min_numel: int = MIN_NUMEL) -> dict[str, torch.Tensor]:
    """The int8 form of a state dict: large tensors as (int8, scales), the others unchanged (float32)."""
    out: dict[str, torch.Tensor] = {}
    for name, value in tensors.items():
        if name.endswith(SCALE_SUFFIX):
            raise ValueError(f"tensor {name!r} already ends with {SCALE_SUFFIX!r}: the state dict is quantized already")
        if not _quantizable(value, min_numel):
            out[name] = value.detach().contiguous()
            continue
        w = value.detach().float().reshape(value.shape[0], -1)  # (rows, rest)
        scale = w.abs().amax(dim=1) / 127.0  # (rows,)
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))  # an all-zero row: q = 0 with any scale
        q = torch.round(w / scale[:, None]).clamp_(-127, 127).to(torch.int8)
        out[name] = q.reshape(value.shape).contiguous()
        out[name + SCALE_SUFFIX] = scale.contiguous()
    return out


def is_quantized(tensors: dict[str, torch.Tensor]) -> bool:
    return any(name.endswith(SCALE_SUFFIX) for name in tensors)


def dequantize_tensors(tensors: dict[str, torch.Tensor], source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """The float32 state dict of `quantize_tensors`' output (a float state dict is returned as it is). ValueError
    naming the tensor when a scale has no int8 tensor, or a shape or dtype does not fit."""
    if not is_quantized(tensors):
        return tensors
    out: dict[str, torch.Tensor] = {}
    for name, value in tensors.items():
        if name.endswith(SCALE_SUFFIX):
            base = name[: -len(SCALE_SUFFIX)]
            if base not in tensors:
                raise ValueError(f"{source}: scale tensor {name} has no int8 tensor {base}")
            continue
        scale = tensors.get(name + SCALE_SUFFIX)
        if scale is None:
            out[name] = value
            continue
        if value.dtype != torch.int8 or scale.dim() != 1 or scale.shape[0] != value.shape[0]:
            raise ValueError(f"{source}: tensor {name} ({value.dtype}, shape {tuple(value.shape)}) does not fit its "
                             f"scales (shape {tuple(scale.shape)}): expected int8 with one scale per row")
        shape = (-1,) + (1,) * (value.dim() - 1)
        out[name] = value.float() * scale.float().reshape(shape)
    return out


def max_error(original: dict[str, torch.Tensor], quantized: dict[str, torch.Tensor]) -> float:
    """The largest |W - dequantized W| over all tensors."""
    restored = dequantize_tensors(quantized)
    return max((float((original[k].float() - restored[k].float()).abs().max()) for k in original if original[k].numel()),
               default=0.0)


def quantize_checkpoint(*, source: str, out: str, min_numel: int = MIN_NUMEL) -> int:
    """Write the int8 copy of a checkpoint folder (flow, scorer or CrowdSurfer): model.safetensors with the large
    tensors in int8 and config.json with the new SHA-256 and `meta.quantized` (scheme, the source's SHA-256, the
    largest weight error). Loading it needs nothing new: `load_weights` dequantizes.

    Args:
        source: a checkpoint folder (model.safetensors and config.json), float32.
        out: the folder to write (created; its model.safetensors and config.json are replaced atomically).
        min_numel: tensors with fewer elements stay float32.
    """
    import json
    from pathlib import Path

    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from crowdfm.errors import ConfigError
    from crowdfm.io import file_sha256
    from crowdfm.models.checkpoint import CONFIG_FILE, HASH_KEY, WEIGHTS_FILE, save_tensors

    src, dest = Path(source), Path(out)
    if isinstance(min_numel, bool) or not isinstance(min_numel, int) or min_numel < 1:
        raise ConfigError(f"min_numel must be a positive integer, got {min_numel!r}")
    if dest.exists() and dest.resolve() == src.resolve():
        raise ConfigError(f"source and out are the same folder ({source!r}); write the copy into another one")
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        if not (src / name).is_file():
            raise ConfigError(f"source {source!r} has no {name}: it is not a checkpoint folder")
    try:
        saved = json.loads((src / CONFIG_FILE).read_text())
        tensors = load_file(str(src / WEIGHTS_FILE))
    except (json.JSONDecodeError, SafetensorError) as e:
        raise ConfigError(f"source {source!r} is not readable: {e}") from None
    if is_quantized(tensors):
        raise ConfigError(f"source {source!r} is int8 already")
    fmt = saved.get("format") if isinstance(saved, dict) else None
    if not isinstance(fmt, str):
        raise ConfigError(f"{src / CONFIG_FILE}: no \"format\" entry; is this a crowdfm checkpoint?")
    quantized = quantize_tensors(tensors, min_numel)
    error = max_error(tensors, quantized)
    meta = dict(saved.get("meta") or {})
    meta["quantized"] = {"scheme": scheme(min_numel),
                         "source_sha256": saved.get(HASH_KEY) or file_sha256(src / WEIGHTS_FILE),
                         "max_weight_error": error}
    dest.mkdir(parents=True, exist_ok=True)
    save_tensors(quantized, dest, {**saved, "meta": meta}, {"format": fmt, "quantized": scheme(min_numel)})
    n_int8 = sum(1 for k in quantized if k.endswith(SCALE_SUFFIX))
    before, after = (src / WEIGHTS_FILE).stat().st_size, (dest / WEIGHTS_FILE).stat().st_size
    print(f"{dest / WEIGHTS_FILE}: {n_int8} of {len(tensors)} tensors in int8, {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB, "
          f"largest weight error {error:.2e}")
    return 0
