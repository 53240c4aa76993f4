"""The flow's vector field as frozen TorchScript, for planning (inference only).

    velocity = FrozenField(model)                          # model: an eval-mode FlowModel
    coeffs = sample(model, context, 64, steps=5, generator=g, velocity=velocity)

`FrozenField(model)(xi_tau, tau, context)` computes `model.velocity(xi_tau, tau, context)` with the U-Net traced
(`torch.jit.trace`) and frozen (`torch.jit.freeze`: weights folded in as constants, the Python module calls
gone) once per input shape (the number of draws, the context batch, the dtype), on the first call with that
shape. The same operators run on the same inputs, so the result is the eager one up to float rounding (the
tests compare them). Measured on the shipped U-Net at K = 64, 1 thread: bench/bench_frozen.py.

The frozen copies hold the weights as they were when traced: after changing the model's weights, make a new
FrozenField. Training and anything that needs gradients uses the eager model.
"""

from __future__ import annotations

import warnings

import torch

from crowdfm.errors import ConfigError
from crowdfm.models.flow import Context, FlowModel


class FrozenField:
    """`model.velocity` through frozen TorchScript copies of its U-Net, one per input shape (see the module)."""

    def __init__(self, model: FlowModel):
        if model.training:
            raise ConfigError("FrozenField needs an eval-mode model (call model.eval() first): a frozen copy "
                              "cannot follow train-mode behaviour")
        self.model = model
        self._cross = model.config.unet.cross_attention
        self._frozen: dict[tuple, torch.jit.ScriptModule] = {}

    def __call__(self, xi_tau: torch.Tensor, tau: torch.Tensor | float, context: Context) -> torch.Tensor:
        """xi_tau (B * K, 2, n+1) normalised, tau scalar or 0-dim tensor, context of batch B -> v (B * K, 2, n+1)."""
        tau = torch.as_tensor(tau, dtype=xi_tau.dtype, device=xi_tau.device).reshape(())  # () flow time
        args = (xi_tau, tau, context.pooled) + ((context.tokens,) if self._cross else ())
        key = tuple((tuple(a.shape), a.dtype, str(a.device)) for a in args)
        frozen = self._frozen.get(key)
        if frozen is None:
            frozen = self._frozen[key] = self._freeze(args)
        return frozen(*args)

    def _freeze(self, args: tuple[torch.Tensor, ...]) -> torch.jit.ScriptModule:
        # Traced outside inference mode (inference tensors cannot become the graph's constants), without grad;
        # on clones, so that the caller's inference tensors are not captured either.
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            # The tracer warns of the U-Net's shape tests (padding, draws per context row): shapes are part of
            # the cache key, so each frozen copy only ever sees the shapes it was traced with.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            # torch 2.13 marks TorchScript deprecated, and it is still the one of its runtimes that is faster
            # here (torch.export's module is not: bench/bench_frozen.py); torch is pinned in pyproject.toml.
            warnings.simplefilter("ignore", DeprecationWarning)
            example = tuple(a.clone() for a in args)
            traced = torch.jit.trace(self.model.unet, example, check_trace=False)
            return torch.jit.freeze(traced.eval())
