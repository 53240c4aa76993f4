"""The planning cycle's networks as frozen TorchScript (inference only).

    velocity = FrozenField(model)            # model.velocity(xi_tau, tau, context): the U-Net
    encode = FrozenEncoder(model)            # model.encode(inputs) -> Context: normaliser + context encoder
    logits = FrozenScorer(scorer)            # scorer(inputs, candidates) with every candidate real
    coeffs = sample(model, encode(inputs), 64, steps=5, generator=g, velocity=velocity)

Each traces its module (`torch.jit.trace`) and freezes it (`torch.jit.freeze`: weights folded in as constants,
the Python module calls gone) once per input shape (shapes, dtypes and devices of every tensor input: the number
of draws, of points and tracks, of candidates), on the first call with that shape. The same operators run on the
same inputs, so the results are the eager ones up to float rounding (the tests compare them on observations the
trace never saw: masks and values are inputs of the trace, only shapes are fixed). Measured at K = 64, 1 thread,
interleaved with eager (bench/bench_cycle_stages.py): about 0.74x per U-Net pass, 0.3x for an encoder, 0.6x for
the scorer's fusion Transformer.

A frozen copy holds the weights as they were when traced: after changing a model's weights make new ones.
Training and anything that needs gradients use the eager modules. torch 2.13 marks TorchScript deprecated, but it
is the one of its runtimes that is faster here (a torch.export module runs as slowly as eager); torch is pinned.
"""

from __future__ import annotations

import threading
import warnings
from collections.abc import Mapping

import torch
from torch import nn

from crowdfm.errors import ConfigError
from crowdfm.models.flow import Context, FlowModel


def _signature(value) -> tuple:
    """The shape key of a call's arguments: (shape, dtype, device) of every tensor, dict keys in order."""
    if isinstance(value, torch.Tensor):
        return (tuple(value.shape), value.dtype, str(value.device))
    if isinstance(value, Mapping):
        return tuple((k, _signature(v)) for k, v in value.items())
    if isinstance(value, (tuple, list)):
        return tuple(_signature(v) for v in value)
    raise ConfigError(f"a frozen module takes tensors, dicts and tuples of them, got {type(value).__name__}")


def _clone(value):
    if isinstance(value, torch.Tensor):
        return value.clone()
    if isinstance(value, Mapping):
        return {k: _clone(v) for k, v in value.items()}
    return tuple(_clone(v) for v in value)


def _check_eval(module: nn.Module) -> None:
    if module.training:
        raise ConfigError(f"a frozen {type(module).__name__} needs an eval-mode module (call .eval() first): a "
                          "frozen copy cannot follow train-mode behaviour")


class FrozenModule:
    """`module(*args)` through frozen TorchScript copies of `module`, one per argument shape (see the module doc)."""

    def __init__(self, module: nn.Module):
        _check_eval(module)
        self.module = module
        self.copies: dict[tuple, torch.jit.ScriptModule] = {}
        self._lock = threading.Lock()  # one trace at a time (the planner may call from two threads)

    def __call__(self, *args):
        key = _signature(args)
        frozen = self.copies.get(key)
        if frozen is None:
            with self._lock:
                frozen = self.copies.get(key) or self._freeze(args)
                self.copies[key] = frozen
        return frozen(*args)

    def _freeze(self, args: tuple) -> torch.jit.ScriptModule:
        # Traced outside inference mode (inference tensors cannot become the graph's constants), without grad,
        # on clones (the caller's inference tensors are not captured either).
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            # The tracer warns of the modules' shape tests (padding, empty sets, draws per context row): shapes
            # are the cache key, so each copy only sees the shapes it was traced with. And of TorchScript's
            # deprecation (see the module docstring).
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = torch.jit.trace(self.module, _clone(args), check_trace=False, strict=False)
            return torch.jit.freeze(traced.eval())


class FrozenField:
    """`model.velocity` through frozen copies of its U-Net (`crowdfm.models.flow.VelocityField`)."""

    def __init__(self, model: FlowModel):
        _check_eval(model)
        self.model = model
        self._cross = model.config.unet.cross_attention
        self._unet = FrozenModule(model.unet)

    def __call__(self, xi_tau: torch.Tensor, tau: torch.Tensor | float, context: Context) -> torch.Tensor:
        """xi_tau (B * K, 2, n+1) normalised, tau scalar or 0-dim tensor, context of batch B -> v (B * K, 2, n+1)."""
        tau = torch.as_tensor(tau, dtype=xi_tau.dtype, device=xi_tau.device).reshape(())  # () an input, not a constant
        return self._unet(xi_tau, tau, context.pooled, *((context.tokens,) if self._cross else ()))


class _Encode(nn.Module):
    """normalise_inputs + ContextEncoder as one module: inputs -> (tokens (B, T, D), pooled (B, D))."""

    def __init__(self, model: FlowModel):
        super().__init__()
        self.normalizer, self.encoder = model.normalizer, model.encoder

    def forward(self, inputs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        return self.encoder(self.normalizer.normalize_inputs(inputs))


class FrozenEncoder:
    """`model.encode(inputs) -> Context` through frozen copies of the normaliser and the context encoder."""

    def __init__(self, model: FlowModel):
        _check_eval(model)
        self._encode = FrozenModule(_Encode(model).eval())

    def __call__(self, inputs: dict[str, torch.Tensor]) -> Context:
        return Context(*self._encode(inputs))


class _ScoreAll(nn.Module):
    """scorer(inputs, candidates) with no candidate mask (every candidate real): -> logits (B, K)."""

    def __init__(self, scorer: nn.Module):
        super().__init__()
        self.scorer = scorer

    def forward(self, inputs: dict[str, torch.Tensor], candidates: torch.Tensor) -> torch.Tensor:
        return self.scorer(inputs, candidates, None)


class FrozenScorer:
    """`scorer(inputs, candidates)` (every candidate real, as the planner scores) through frozen copies."""

    def __init__(self, scorer: nn.Module):
        _check_eval(scorer)
        self._score = FrozenModule(_ScoreAll(scorer).eval())

    def __call__(self, inputs: dict[str, torch.Tensor], candidates: torch.Tensor) -> torch.Tensor:
        """inputs (a batch of B), candidates (B, K, 2, n+1) metres -> logits (B, K)."""
        return self._score(inputs, candidates)
