"""Exponential moving average of a module's weights, with Diffusion Policy's warm-up schedule.

decay(step) = clamp(1 - (1 + step / inv_gamma) ** -power, min_decay, max_decay): with power 0.75
the average forgets fast early on (decay 0 at step 0) and settles at max_decay.  Parameters that do
not train (frozen encoder, frozen base) and buffers are copied, not averaged, as Diffusion Policy
does.  The shadow weights are a flat name -> tensor dict, so the EMA never deep-copies modules that
hold references to others.
"""

from __future__ import annotations

import torch
from torch import nn

from bridge.training.config import EMAConfig


class EMA:
    def __init__(self, module: nn.Module, cfg: EMAConfig | None = None):
        self.cfg = cfg if cfg is not None else EMAConfig()
        self.step = 0
        self.shadow: dict[str, torch.Tensor] = {k: v.detach().clone() for k, v in module.state_dict().items()}
        self._pairs: tuple | None = None  # (module id, averaged shadows, their sources, copied shadows, sources)

    def decay(self, step: int | None = None) -> float:
        c = self.cfg
        step = max(0, (self.step if step is None else step) - c.update_after_step - 1)
        if step <= 0:
            return 0.0
        value = 1.0 - (1.0 + step / c.inv_gamma) ** -c.power
        return float(min(max(value, c.min_decay), c.max_decay))

    def _pairs_for(self, module: nn.Module) -> tuple:
        """Shadow/source tensor lists, built once per module: a state_dict() walk every step costs as
        much as the update itself for small heads.  Sources are the Parameter objects (they survive
        ``module.to()``); the trainer does not replace buffers during a run."""
        if self._pairs is None or self._pairs[0] != id(module):
            trainable = {n for n, p in module.named_parameters() if p.requires_grad}
            avg, src, cdst, csrc = [], [], [], []
            for name, value in module.state_dict(keep_vars=True).items():
                s = self.shadow[name]
                if name in trainable and value.is_floating_point() and value.dtype == s.dtype:
                    avg.append(s), src.append(value)
                else:
                    cdst.append(s), csrc.append(value)
            self._pairs = (id(module), avg, src, cdst, csrc)
        return self._pairs

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        d = self.decay()  # of the updates done so far, as Diffusion Policy's EMAModel
        self.step += 1
        _, avg, src, cdst, csrc = self._pairs_for(module)
        if avg:  # shadow <- d * shadow + (1 - d) * value, in foreach kernels
            torch._foreach_lerp_(avg, [v.detach() for v in src], 1.0 - d)
        for s, v in zip(cdst, csrc):
            s.copy_(v.detach())

    @torch.no_grad()
    def copy_to(self, module: nn.Module) -> None:
        module.load_state_dict(self.shadow)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return self.shadow

    def load_state_dict(self, shadow: dict[str, torch.Tensor], step: int) -> None:
        missing = set(self.shadow) ^ set(shadow)
        if missing:
            raise ValueError(f"EMA state does not match the module: {sorted(missing)[:5]}")
        for k, v in shadow.items():
            self.shadow[k].copy_(v)
        self.step = int(step)
