"""ConditionalUnet1D: the temporal denoiser of Diffusion Policy, conditioned by FiLM.

The action chunk (B, H, A) is treated as an A-channel 1-D signal over the horizon.  Every residual
block is modulated by the diffusion-step embedding and the global conditioning (the flattened
Z_latent) through FiLM: a per-channel scale and bias predicted from the conditioning vector.
Paper defaults: down dims [128, 256, 512] (base) / [96, 192, 384] (support), kernel 5, 8 groups,
step embedding 32.

FiLM's linear map of [step embedding, conditioning] is split into a step part and a conditioning
part (exactly the linear of the concatenation).  The conditioning is fixed across the denoising loop
and the DDIM timesteps are fixed across control steps, so a sampler can compute both parts ahead
(:meth:`ConditionalUnet1D.prepare_cond`, :meth:`ConditionalUnet1D.step_films`) and pass the summed
per-block FiLM vectors to :meth:`forward` (same maths; at batch 1 on a CPU it removes a third of
the small ops whose dispatch cost rivals the convolutions).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class SinusoidalStepEmbedding(nn.Module):
    """Transformer-style sin/cos embedding of the (integer) diffusion timestep."""

    def __init__(self, dim: int):
        super().__init__()
        if dim % 2:
            raise ValueError(f"diffusion step embedding dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / max(half - 1, 1))
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)  # float32; callers cast to the net's dtype


class MatmulConv1d(nn.Conv1d):
    """A Conv1d that, once :meth:`pack`-ed for inference, runs as im2col + one matmul.

    At batch 1 the U-Net is bound by streaming its weights.  PyTorch's CPU conv takes a slow
    unfold + GEMM path for tiny batches (and a slower one for bf16); a matmul against weights
    pre-arranged for it ran 1.7-2.5x faster per convolution here (weights in cache), and in bf16 reads
    half the bytes.  Same
    parameters and result as ``nn.Conv1d``; unpacked (training) modules use the native kernel.
    """

    def pack(self) -> None:
        """Pre-arrange the weights of an inference copy (call again after the weights change)."""
        w = self.weight.detach().reshape(self.out_channels, -1)
        # fp32: (K, N) for x @ W; bf16: (N, K) for F.linear (the faster kernel for each dtype here)
        self.__dict__["_packed"] = w.contiguous() if w.dtype == torch.bfloat16 else w.t().contiguous()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        packed = self.__dict__.get("_packed")
        if packed is None or packed.dtype != x.dtype or self.groups != 1 or self.dilation[0] != 1:
            return super().forward(x)
        k, p, stride = self.kernel_size[0], self.padding[0], self.stride[0]
        B, C, L = x.shape
        cols = F.pad(x, (p, p)).unfold(2, k, stride) if (k > 1 or stride > 1) else x.unsqueeze(-1)  # (B, C, Lout, k)
        Lout = cols.shape[2]
        cols = cols.permute(0, 2, 1, 3).reshape(B * Lout, C * k)
        return _packed_matmul(cols, packed, self.bias).reshape(B, Lout, self.out_channels).transpose(1, 2)


class MatmulConvTranspose1d(nn.ConvTranspose1d):
    """A ConvTranspose1d that, once :meth:`pack`-ed, runs as one matmul + overlap-add (col2im).

    Same role as :class:`MatmulConv1d` for the U-Net's upsampling layers.
    """

    def pack(self) -> None:
        w = self.weight.detach()  # (C_in, C_out, k)
        w = w.reshape(w.shape[0], -1)  # (C_in, C_out * k)
        self.__dict__["_packed"] = w.t().contiguous() if w.dtype == torch.bfloat16 else w.contiguous()

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        packed = self.__dict__.get("_packed")
        if (packed is None or packed.dtype != x.dtype or output_size is not None or self.groups != 1
                or self.dilation[0] != 1 or self.output_padding[0] != 0):
            return super().forward(x, output_size)
        k, s, p = self.kernel_size[0], self.stride[0], self.padding[0]
        B, C, L = x.shape
        cols = _packed_matmul(x.transpose(1, 2).reshape(B * L, C), packed, None)  # (B*L, C_out*k)
        cols = cols.reshape(B, L, self.out_channels * k).transpose(1, 2)  # (B, C_out*k, L)
        full = (L - 1) * s + k
        y = F.fold(cols, (1, full), (1, k), stride=(1, s))  # overlap-add the k taps of every input step
        y = y[:, :, 0, p:full - p]
        return y + self.bias[None, :, None] if self.bias is not None else y


def _packed_matmul(cols: torch.Tensor, packed: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """cols (M, K) times packed weights: bf16 (N, K) via F.linear, fp32 (K, N) via addmm/mm."""
    if packed.dtype == torch.bfloat16:
        return F.linear(cols, packed, bias)
    return torch.addmm(bias, cols, packed) if bias is not None else cols @ packed


class _MishCPU(torch.autograd.Function):
    """Mish, x * tanh(softplus(x)), as x * n / (n + 2) with n = e^x (e^x + 2) (the same function:
    tanh(log(1 + e^x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1)), and its derivative
    tanh(sp) + x * (1 - tanh(sp)^2) * sigmoid(x) from the saved e^x.  One exp instead of
    aten's exp, log1p and tanh per element: forward + backward of a (64, 32, 24) activation ran
    2.3x faster on an AVX2 EPYC, the cpu base expert's whole forward + backward 1.06x
    (``benchmarks/train_step_overheads.py``).  e^x is taken at min(x, 20), where tanh(softplus(x))
    is 1 in fp32."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        e = torch.exp(x.clamp(max=20.0))
        n = e * (e + 2.0)
        t = n / (n + 2.0)
        ctx.save_for_backward(x, t, e)
        return x * t

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        x, t, e = ctx.saved_tensors
        return grad * (t + x * (1.0 - t * t) * (e / (1.0 + e)))


def mish(x: torch.Tensor) -> torch.Tensor:
    """Mish; a CPU training pass (fp32, a gradient to take) uses :class:`_MishCPU`, inference and
    GPUs keep aten's single kernel (at batch 1 one kernel beats several)."""
    if x.requires_grad and x.device.type == "cpu" and x.dtype == torch.float32:
        return _MishCPU.apply(x)
    return F.mish(x)


class Mish(nn.Module):
    """``nn.Mish`` through :func:`mish` (no parameters: state dicts are unchanged)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int):
        super().__init__(
            MatmulConv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_ch),
            Mish(),
        )


class FiLMResidualBlock(nn.Module):
    """Two conv blocks; the first's output is FiLM-modulated (scale * x + bias) by the conditioning."""

    def __init__(self, in_ch: int, out_ch: int, step_dim: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.out_ch = out_ch
        self.conv1 = Conv1dBlock(in_ch, out_ch, kernel_size, n_groups)
        self.conv2 = Conv1dBlock(out_ch, out_ch, kernel_size, n_groups)
        # FiLM generator: Mish then linear on [step_emb, cond]; kept as two linears (exactly the
        # linear of the concatenation) so the cond part can be cached across denoising steps.
        self.film_step = nn.Linear(step_dim, 2 * out_ch)
        self.film_cond = nn.Linear(cond_dim, 2 * out_ch, bias=False) if cond_dim > 0 else None
        self.skip = MatmulConv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def cond_part(self, cond: torch.Tensor | None) -> torch.Tensor | None:
        if self.film_cond is None or cond is None:
            return None
        return self.film_cond(mish(cond))

    def step_part(self, step_emb: torch.Tensor) -> torch.Tensor:
        return self.film_step(mish(step_emb))

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """``film`` (B, 2 * out_ch): the summed step and conditioning FiLM vector of this block."""
        scale, bias = film.unsqueeze(-1).chunk(2, dim=1)
        h = torch.addcmul(bias, scale, self.conv1(x))
        h = self.conv2(h)
        return h + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """U-Net over the action horizon; ``forward(sample (B,H,A), timestep (B,), cond (B,C)) -> (B,H,A)``."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...] = (128, 256, 512),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 32,
    ):
        super().__init__()
        down_dims = tuple(int(d) for d in down_dims)
        if not down_dims:
            raise ValueError("down_dims must not be empty")
        for d in down_dims:
            if d % n_groups:
                raise ValueError(f"every down dim must be divisible by n_groups={n_groups}, got {down_dims}")
        self.action_dim = action_dim
        self.cond_dim = cond_dim
        self.n_levels = len(down_dims)
        self.step_encoder = nn.Sequential(
            SinusoidalStepEmbedding(step_embed_dim),
            nn.Linear(step_embed_dim, 4 * step_embed_dim),
            Mish(),
            nn.Linear(4 * step_embed_dim, step_embed_dim),
        )
        block = lambda i, o: FiLMResidualBlock(i, o, step_embed_dim, cond_dim, kernel_size, n_groups)  # noqa: E731

        dims = (action_dim,) + down_dims
        self.down = nn.ModuleList()
        for level, (d_in, d_out) in enumerate(zip(dims[:-1], dims[1:])):
            last = level == len(down_dims) - 1
            self.down.append(nn.ModuleList([
                block(d_in, d_out),
                block(d_out, d_out),
                MatmulConv1d(d_out, d_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        mid = down_dims[-1]
        self.mid = nn.ModuleList([block(mid, mid), block(mid, mid)])
        self.up = nn.ModuleList()
        for d_out, d_in in reversed(list(zip(down_dims[:-1], down_dims[1:]))):
            self.up.append(nn.ModuleList([
                block(2 * d_in, d_out),
                block(d_out, d_out),
                MatmulConvTranspose1d(d_out, d_out, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups),
            MatmulConv1d(down_dims[0], action_dim, 1),
        )

    def _blocks(self):
        for level in self.down:
            yield level[0]
            yield level[1]
        yield from self.mid
        for level in self.up:
            yield level[0]
            yield level[1]

    def prepare_cond(self, cond: torch.Tensor | None) -> list[torch.Tensor | None]:
        """Per-block FiLM contribution (B, 2C) of the global conditioning (constant over denoising)."""
        return [b.cond_part(cond) for b in self._blocks()]

    def step_films(self, timesteps: torch.Tensor, dtype: torch.dtype | None = None) -> list[torch.Tensor]:
        """Per-block FiLM contribution (T, 2C) of each diffusion timestep in ``timesteps`` (T,)."""
        dtype = dtype or self.step_encoder[1].weight.dtype
        emb = self.step_encoder[1:](self.step_encoder[0](timesteps.reshape(-1)).to(dtype))
        return [b.step_part(emb) for b in self._blocks()]

    @staticmethod
    def join_films(step_films: list[torch.Tensor], cond_films: list[torch.Tensor | None]) -> list[torch.Tensor]:
        """Per-block FiLM vectors: the step part plus the conditioning part (where there is one)."""
        return [s if c is None else s + c for s, c in zip(step_films, cond_films)]

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor | int,
        cond: torch.Tensor | None = None,
        cond_film: list[torch.Tensor | None] | None = None,
        film: list[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Predict the noise in ``sample`` (B, H, A) at ``timestep`` (B,) or scalar.

        Conditioning: ``cond`` (B, C), or its cached ``prepare_cond(cond)``, or the complete per-block
        FiLM vectors ``film`` (step + conditioning parts; ``timestep`` is then ignored).
        """
        B, H, _ = sample.shape
        if H % (2 ** (self.n_levels - 1)):
            raise ValueError(f"horizon {H} must be divisible by {2 ** (self.n_levels - 1)} "
                             f"for {self.n_levels} U-Net levels")
        if film is None:
            if not torch.is_tensor(timestep):
                timestep = torch.tensor([timestep], device=sample.device)
            timestep = timestep.reshape(-1).to(sample.device).expand(B)
            if cond_film is None:
                cond_film = self.prepare_cond(cond)
            film = self.join_films(self.step_films(timestep, sample.dtype), cond_film)
        films = iter(film)

        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res1(x, next(films))
            x = res2(x, next(films))
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, next(films))
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res1(x, next(films))
            x = res2(x, next(films))
            x = upsample(x)
        x = self.final(x)
        return x.transpose(1, 2)
