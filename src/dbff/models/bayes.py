"""Bayes-UNet/e2 (DBFF): a Bayes-filter factorisation of map completion on top of UNet/e2.

The paper (Aich et al., Sec. "Deep Bayesian Future Fusion") splits the map at the proximal 6 m:
the proximal region is the filter's state + action, the distal 24 m its noisy measurement.

Layout (``x`` padded to the stride 16; ``P = proximal_px``; latent = stage 5, 1/16 resolution,
``Hl`` latent rows, ``Lp = P / 16`` proximal and ``Ld`` distal latent columns)::

    x[..., :P] --E2Encoder--> proximal features f_p (5 stages) ---------------------------+
    x[..., P:] --E2Encoder--> distal features   f_d (5 stages) -------------------------+ |
    prediction psi:  f_p[5] --(k x 1) conv--> d ch --GRU encoder over the Lp columns-->   | |
                     hidden --GRU decoder unrolls Ld columns left to right--> psi (d ch)  | |
    measurement theta: f_d[5] --1x1 conv--> theta (d ch)                                  | |
    update chi = softmax(q k^T / sqrt(d)) theta, q from psi, k from theta (+ pos. enc.),  | |
                 local along the lateral axis (:class:`LocalCrossAttention`)              | |
    distal latent = 1x1 conv(concat(psi, chi)) -> C5 channels                             | |
    stage-5 latent = [f_p[5] | distal latent] along the forward axis                      | |
    decoder (UNet/e2's) with skips [f_p[k] | f_d[k]], k = 1..4  <--------------------------+-+

Design choices (the paper leaves these open):

- Proximal split: ``proximal_px`` columns, snapped UP to a multiple of the stride (a latent column
  boundary): the paper's 6 m at 2 cm is 300 px -> 304 (the default; 6.08 m). For other grids pass
  :func:`proximal_px_for(grid.proximal_cols) <proximal_px_for>` (e.g. 60 px at 4 cm -> 64). A value
  that is not a multiple of 16 is snapped up and the snapped value is what ``config`` records.
- Encoders: the proximal (prediction) and distal (measurement) encoders SHARE weights: one
  :class:`~dbff.models.unet.E2Encoder` (two halves, RGB and height, as UNet/e2) run separately on
  each region, so the encoders add no parameters over UNet/e2 and cost one UNet/e2 encoder pass.
  Running them separately means neither region sees the other's pixels (zero padding at the
  seam): the prediction depends only on the proximal columns.
- Recurrence: a convolutional GRU whose hidden state is a whole latent column (``d`` channels x
  ``Hl`` rows). Its input-to-state path has a ``gru_kernel`` x 1 conv along the lateral axis
  (lateral context); its state-to-state path is 1 x 1, i.e. per latent row. That keeps the
  lateral receptive field of ``psi`` bounded (a ``k x k`` state-to-state conv would grow it by
  ``k // 2`` rows per column, to the whole map after 94 columns, so a 256-px training strip and a
  1500-px map would see different contexts). Per-row state-to-state weights make it a standard
  GRU with the latent rows as the batch (implemented with ``nn.GRU``, cuDNN on GPU). The reduced
  channel dim ``latent_dim`` (default 64) keeps the parameters within 15 % of UNet/e2. The
  encoder GRU reads the ``Lp`` proximal latent columns left to right; its last state initialises
  the decoder GRU, which unrolls the ``Ld`` distal columns left to right; the decoder's input at
  each step is the sinusoidal encoding of that column's absolute index (its distance from the
  ego), so it knows how far ahead it is predicting.
- Update: queries from ``psi``, keys and values from ``theta``: ``q = Wq (psi + PE_col)``,
  ``k = Wk (theta + PE_col + PE_lat)``, ``v = theta`` (the paper's ``softmax(psi theta^T /
  sqrt(d_theta)) theta`` with learned query/key maps and positional encodings on both sides).
  ``PE_col``: sinusoidal, of the absolute latent column (forward distance; column 0 is the ego in
  strips and full maps alike). ``PE_lat``: learned, of the key's lateral offset from the query
  row, so the attention is equivariant to lateral shifts (strips start at arbitrary rows).
  Local: each query at latent row ``i`` attends to ALL distal columns of the rows
  ``i - r .. i + r`` (``attn_window_rows = 2 r + 1``, default 7 = 112 px at 2 cm, narrower than a
  128-px strip); rows outside the map are masked out. Interior rows of a strip and of a full
  map therefore see the same softmax span. On a full 1500 x 1500 map that is 94 x 75 queries x
  7 x 75 keys, about 1/13 of full attention.
- Decoder input: the prediction and the update are CONCATENATED and mixed by a 1 x 1 conv to the
  stage-5 width (not summed). Proximal latent columns pass the proximal encoder's stage-5
  features unchanged (they are the state; there is no measurement there).
- Skips: the UNet skips (stages 1-4) BYPASS the fusion: they are the encoders' features, proximal
  and distal concatenated along the forward axis, straight into the decoder.
- Options (default off, so the design above is what a plain ``create_model`` builds and older
  checkpoints load unchanged), added because the trained design lets the skips route around the
  filter: removing psi from a demo checkpoint moved its distal L1 by 0.0002, removing the distal
  skips by 0.03. ``update="residual"``: ``chi = psi + sigmoid(W_g [psi, theta]) * attention`` and
  the decoder gets ``fuse(chi)``, a Kalman-like update in which the prediction passes through and
  the measurement corrects it by a learned per-cell gain. ``distal_skip_dropout = p``: in
  training, each sample loses its distal skips (stages 1-4) with probability ``p``, so the
  decoder must also read the distal region through the fused latent. ``distal_skip_gate``: each
  distal skip (stages 1-4) is multiplied by ``sigmoid(G_k(fused distal latent))``, upsampled to
  the skip's resolution, so the detail of the measurement reaches the decoder only where the
  filter's output lets it. ``input_blend``: see
  :class:`~dbff.models.blocks.BevModel`. The quality benchmark (``benchmarks/quality.py`` in the
  source tree) compares the paper's design with UNet/e2 and the classical fills over whole
  held-out worlds and training seeds; the candidates are options so that comparison can be rerun.
- Chosen on development worlds (8 cm science scale, earlier rounds, intervals that treated
  overlapping maps as independent, so narrower than they should be): the filter was not used
  by any design: ``psi=0``, ``chi=0`` and ``distal-latent=0`` each moved the paper's design's
  MAE by at most 0.4 %, while ``distal-skips=0`` doubled its height MAE; skip dropout made the
  decoder lean less on the skips (x1.14 instead of x2.2) and the gated skips made it read the
  filter's output (``distal-latent=0``: +4.5 % RGB MAE), but ``psi=0`` stayed at 1.000 in every
  design, and neither candidate beat the paper's design. So the default stays the paper's design.
- Cost: the two encoder passes cover the same padded area as UNet/e2's single pass; the
  recurrence, the attention and the fusion run at 1/16 resolution (1-3 % of a full-map
  forward on the CPU), so full-map inference costs about 1.0-1.1x UNet/e2
  (``benchmarks/bench_models.py`` measures it; the target was at most 1.3x).
- ``encode`` returns the encoders' features (proximal | distal along the forward axis), stage 5
  included, before fusion, so the clustering tool compares like with like across models.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dbff.errors import InputError
from dbff.models.blocks import STRIDE, BevModel, stage_widths
from dbff.models.unet import E2Encoder

log = logging.getLogger(__name__)

UPDATES = ("concat", "residual")
"""How the update reaches the decoder: ``concat``: ``fuse(concat(psi, chi))`` with ``chi`` the
attention (the default); ``residual``: a Kalman-like ``chi = psi + gain * attention`` (``gain`` a
sigmoid of a 1x1 conv of ``[psi, theta]``), ``fuse(chi)``, so the prediction passes through."""

DEFAULT_PROXIMAL_PX = 304
"""The paper's 6 m at 2 cm (300 px) snapped up to the stride 16 (one latent column = 32 cm)."""


def proximal_px_for(proximal_cols: int, stride: int = STRIDE) -> int:
    """Proximal split (px) for a grid with ``proximal_cols`` proximal columns: snapped UP to a
    multiple of ``stride`` (a latent column boundary); 300 -> 304, 60 -> 64."""
    if proximal_cols < 1:
        raise InputError(f"proximal_px must be >= 1 column, got {proximal_cols}")
    return -(-int(proximal_cols) // stride) * stride


def column_encoding(cols: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal encoding ``(len(cols), dim)`` of latent column indices (float tensor); the
    transformer formula, ``sin``/``cos`` pairs with wavelengths from 2 pi to 10000 * 2 pi."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, device=cols.device, dtype=torch.float32) / max(half, 1))
    ang = cols.to(torch.float32)[:, None] * freq[None, :]
    enc = torch.cat([ang.sin(), ang.cos()], dim=1)
    if enc.shape[1] < dim:  # odd dim: one zero channel
        enc = F.pad(enc, (0, dim - enc.shape[1]))
    return enc


class LocalCrossAttention(nn.Module):
    """Scaled dot-product cross-attention, local along the lateral axis.

    ``forward(psi (B, d, Hl, Lq), theta (B, d, Hl, Lk), q_col0, k_col0) -> chi (B, d, Hl, Lq)``:
    the query at (row ``i``, column ``c``) attends to every key column of the rows ``|j - i| <=
    r`` (``window_rows = 2 r + 1``; rows outside ``[0, Hl)`` are masked out)::

        q = Wq (psi[:, :, i, c] + PE_col(q_col0 + c))
        k = Wk (theta[:, :, j, c'] + PE_col(k_col0 + c') + PE_lat(j - i))
        chi[:, :, i, c] = sum_{j, c'} softmax_{j, c'}(q . k / sqrt(d)) theta[:, :, j, c']

    ``q_col0``/``k_col0``: absolute latent column of the first query/key column (forward
    distance from the ego). See the module docstring for why it is local and where the encodings
    come from.
    """

    def __init__(self, dim: int, window_rows: int = 7) -> None:
        super().__init__()
        if window_rows < 1 or window_rows % 2 == 0:
            raise InputError(f"attn_window_rows must be a positive odd number of latent rows, got {window_rows}")
        self.dim = dim
        self.window_rows = window_rows
        self.q_proj = nn.Linear(dim, dim)
        # No key bias: it would add q . b to every score of a query, which the softmax cancels.
        self.k_proj = nn.Linear(dim, dim, bias=False)
        self.lateral = nn.Parameter(torch.randn(window_rows, dim) * 0.02)

    def forward(self, psi: torch.Tensor, theta: torch.Tensor, q_col0: int, k_col0: int) -> torch.Tensor:
        b, d, hl, lq = psi.shape
        lk = theta.shape[-1]
        w = self.window_rows
        r = w // 2
        dev = psi.device
        pe_q = column_encoding(torch.arange(q_col0, q_col0 + lq, device=dev), d)  # (Lq, d)
        pe_k = column_encoding(torch.arange(k_col0, k_col0 + lk, device=dev), d)  # (Lk, d)
        q = self.q_proj(psi.permute(0, 2, 3, 1) + pe_q.to(psi.dtype))  # (B, Hl, Lq, d)
        th = theta.permute(0, 2, 3, 1)  # (B, Hl, Lk, d)
        k_base = self.k_proj(th + pe_k.to(th.dtype))  # (B, Hl, Lk, d)
        # Wk is linear: Wk(theta + PE_col + PE_lat) = Wk(theta + PE_col) + Wk PE_lat.
        k_lat = self.k_proj(self.lateral)  # (w, d)
        # Windows of rows i-r..i+r for every row i: pad r rows each side, unfold along rows.
        k_win = F.pad(k_base, (0, 0, 0, 0, r, r)).unfold(1, w, 1)  # (B, Hl, Lk, d, w)
        v_win = F.pad(th, (0, 0, 0, 0, r, r)).unfold(1, w, 1)
        k_win = k_win.permute(0, 1, 4, 2, 3) + k_lat.to(k_win.dtype)[None, None, :, None, :]  # (B, Hl, w, Lk, d)
        v_win = v_win.permute(0, 1, 4, 2, 3)
        rows = torch.arange(hl, device=dev)[:, None] + torch.arange(-r, r + 1, device=dev)[None, :]
        valid = ((rows >= 0) & (rows < hl))[:, :, None].expand(hl, w, lk).reshape(1, hl, 1, w * lk)
        # Rows act as attention heads: 4-D (B, Hl, L, d) operands, which ONNX export also takes.
        k_win = k_win.reshape(b, hl, w * lk, d)
        v_win = v_win.reshape(b, hl, w * lk, d)
        chi = F.scaled_dot_product_attention(q, k_win, v_win, attn_mask=valid)  # scale 1/sqrt(d)
        return chi.permute(0, 3, 1, 2)


class ColumnGRU(nn.Module):
    """Column-wise recurrent encoder-decoder over latent columns (the prediction step's RNN).

    ``forward(prox (B, C, Hl, Lp), n_out, col0) -> psi (B, d, Hl, n_out)``: a ``kernel x 1`` conv
    along the lateral axis maps the proximal latent to ``d`` channels; the encoder GRU reads its
    ``Lp`` columns left to right (hidden state: a whole latent column, per-row state-to-state
    weights); its final state initialises the decoder GRU, which unrolls ``n_out`` columns left
    to right with the sinusoidal encoding of each column's absolute index ``col0 + t`` as input.
    """

    def __init__(self, c_in: int, dim: int, kernel: int = 3) -> None:
        super().__init__()
        if kernel < 1 or kernel % 2 == 0:
            raise InputError(f"gru_kernel must be a positive odd number of latent rows, got {kernel}")
        self.dim = dim
        self.inp = nn.Conv2d(c_in, dim, (kernel, 1), padding=(kernel // 2, 0))
        self.encoder = nn.GRU(dim, dim, batch_first=True)
        self.decoder = nn.GRU(dim, dim, batch_first=True)

    def forward(self, prox: torch.Tensor, n_out: int, col0: int) -> torch.Tensor:
        b, _, hl, lp = prox.shape
        d = self.dim
        u = self.inp(prox).permute(0, 2, 3, 1).reshape(b * hl, lp, d)  # rows are the batch
        dec_in = column_encoding(torch.arange(col0, col0 + n_out, device=prox.device), d)
        dec_in = dec_in[None].expand(b * hl, n_out, d)
        # GRUs in fp32 outside autocast: CPU autocast has no bf16 GRU kernel and the recurrence
        # is a small part of the cost.
        with torch.autocast(device_type=prox.device.type, enabled=False):
            _, h = self.encoder(u.float())
            out, _ = self.decoder(dec_in.contiguous(), h)
        return out.to(u.dtype).reshape(b, hl, n_out, d).permute(0, 3, 1, 2)


@dataclass
class BayesLatents:
    """Stage-5 latents of one forward pass (``x`` padded to the stride): ``psi`` prediction and
    ``theta`` measurement (both ``(B, d, Hl, Ld)``), ``chi`` update (same shape), ``col0 = Lp``
    the first distal latent column."""

    psi: torch.Tensor
    theta: torch.Tensor
    chi: torch.Tensor
    col0: int


class BayesUNetE2(BevModel):
    """Bayes-UNet/e2 (DBFF): UNet/e2's encoder halves and decoder with a prediction (column GRU
    on the proximal latent), measurement (distal latent) and update (local cross-attention)
    step at stage 5. See the module docstring for every design choice.

    Arguments: ``base_channels`` (UNet/e2's, default 16), ``proximal_px`` (split column, snapped
    up to the stride; default 304), ``attn_window_rows`` (odd; default 7 latent rows = 112 px),
    ``latent_dim`` (channels of psi/theta/chi; default 64), ``gru_kernel`` (lateral kernel of the
    GRU input conv; default 3). About 2.28 M parameters at the defaults (UNet/e2: 2.08 M).

    Inputs need more than ``proximal_px`` columns (a distal region)."""

    name = "bayes-unet-e2"

    def __init__(
        self,
        base_channels: int = 16,
        proximal_px: int = DEFAULT_PROXIMAL_PX,
        attn_window_rows: int = 7,
        latent_dim: int = 64,
        gru_kernel: int = 3,
        fill_prior: bool = True,
        input_blend: bool = False,
        update: str = "concat",
        distal_skip_dropout: float = 0.0,
        distal_skip_gate: bool = False,
        uncertainty: bool = False,
        scale_head: str = "branch",
    ) -> None:
        snapped = proximal_px_for(proximal_px)
        if snapped != proximal_px:
            log.info("bayes-unet-e2: proximal_px %d snapped up to %d (a multiple of the stride %d)", proximal_px, snapped, STRIDE)
        encoder = E2Encoder(base_channels)
        config = {
            "base_channels": base_channels,
            "proximal_px": snapped,
            "attn_window_rows": attn_window_rows,
            "latent_dim": latent_dim,
            "gru_kernel": gru_kernel,
            "fill_prior": fill_prior,
            "input_blend": input_blend,
            "update": update,
            "distal_skip_dropout": distal_skip_dropout,
            "distal_skip_gate": distal_skip_gate,
            "uncertainty": uncertainty,
            "scale_head": scale_head,
        }
        if update not in UPDATES:
            raise InputError(f"bayes-unet-e2: update {update!r} is not one of {list(UPDATES)}")
        if not 0.0 <= distal_skip_dropout < 1.0:
            raise InputError(f"bayes-unet-e2: distal_skip_dropout must lie in [0, 1), got {distal_skip_dropout}")
        super().__init__(config, encoder.out_channels)
        self.proximal_px = snapped
        c5 = self.stage_channels[-1]
        self.encoder = encoder
        self.prediction = ColumnGRU(c5, latent_dim, gru_kernel)
        self.measurement = nn.Conv2d(c5, latent_dim, 1)
        self.update = LocalCrossAttention(latent_dim, attn_window_rows)
        if update == "residual":
            # chi = psi + gain * attention: the prediction passes through, the measurement corrects it.
            self.gain = nn.Conv2d(2 * latent_dim, latent_dim, 1)
            self.fuse = nn.Conv2d(latent_dim, c5, 1)
        else:
            self.fuse = nn.Conv2d(2 * latent_dim, c5, 1)
        if distal_skip_gate:
            # One 1x1 conv per skip stage from the fused distal latent to that stage's channels;
            # bias 0: every gate starts half open.
            self.skip_gates = nn.ModuleList(nn.Conv2d(c5, c, 1) for c in self.stage_channels[:-1])
            for g in self.skip_gates:
                nn.init.zeros_(g.bias)
        self.decoder = self._make_decoder(self.stage_channels, stage_widths(base_channels))

    def latents(self, x: torch.Tensor) -> BayesLatents:
        """The stage-5 prediction, measurement and update of ``x`` (B, 6, H, W), for inspection."""
        self._check_input(x)
        return self._run(self._prepare(x)[0])[2]

    def _fill_regions(self, width: int) -> list[tuple[int, int]]:
        # The proximal and distal regions are filled apart, so the prediction step still sees
        # nothing of the distal measurement.
        return [(0, self.proximal_px), (self.proximal_px, width)]

    def _check_input(self, x: torch.Tensor) -> None:
        super()._check_input(x)
        if x.shape[-1] <= self.proximal_px:
            raise InputError(
                f"bayes-unet-e2: the input has {x.shape[-1]} forward columns but proximal_px="
                f"{self.proximal_px}; it needs a distal region (use full-length maps or strips, "
                f"or a smaller proximal_px, e.g. proximal_px_for(grid.proximal_cols))"
            )

    def _encode_both(self, x: torch.Tensor) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        p = self.proximal_px
        return self.encoder(x[..., :p]), self.encoder(x[..., p:])

    def _encode_padded(self, x: torch.Tensor) -> list[torch.Tensor]:
        f_p, f_d = self._encode_both(x)
        return [torch.cat([a, b], dim=-1) for a, b in zip(f_p, f_d)]

    def _run(self, x: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor, BayesLatents]:
        f_p, f_d = self._encode_both(x)
        prox5, dist5 = f_p[-1], f_d[-1]
        lp, ld = prox5.shape[-1], dist5.shape[-1]
        theta = self.measurement(dist5)
        psi = self.prediction(prox5, ld, lp).to(theta.dtype)
        att = self.update(psi, theta, lp, lp)
        if self.config["update"] == "residual":
            chi = psi + torch.sigmoid(self.gain(torch.cat([psi, theta], dim=1))) * att
            distal = self.fuse(chi)
        else:
            chi = att
            distal = self.fuse(torch.cat([psi, chi], dim=1))
        latent5 = torch.cat([prox5, distal.to(prox5.dtype)], dim=-1)
        if self.config.get("distal_skip_gate", False):
            f_d = [*self._gate_skips(f_d[:-1], distal), f_d[-1]]
        p = self.config["distal_skip_dropout"]
        if self.training and p > 0:
            # Whole samples lose their distal skips, so the decoder must also read the distal
            # region through the fused latent (at inference every skip is there).
            keep = (torch.rand(x.shape[0], 1, 1, 1, device=x.device) >= p).to(f_d[0].dtype)
            f_d = [f * keep for f in f_d[:-1]] + [f_d[-1]]
        skips = [torch.cat([a, b], dim=-1) for a, b in zip(f_p[:-1], f_d[:-1])]
        return skips, latent5, BayesLatents(psi=psi, theta=theta, chi=chi, col0=lp)

    def _gate_skips(self, skips: list[torch.Tensor], distal: torch.Tensor) -> list[torch.Tensor]:
        """``distal_skip_gate``: each distal skip times ``sigmoid(G_k distal)``, the gate computed at
        the latent resolution and upsampled bilinearly to the skip's (a 1x1 conv commutes with
        the upsampling, so this equals the conv of the upsampled latent)."""
        out = []
        for f, gate in zip(skips, self.skip_gates):
            g = F.interpolate(gate(distal.to(f.dtype)), size=f.shape[-2:], mode="bilinear", align_corners=False)
            out.append(f * torch.sigmoid(g))
        return out

    def _forward_padded(self, x: torch.Tensor) -> torch.Tensor:
        skips, latent5, _ = self._run(x)
        return self.decoder([*skips, latent5])
