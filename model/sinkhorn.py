"""Learnable log-domain Sinkhorn optimal transport with dustbins (SuperGlue / GeoTransformer style).

The fine-matching head scores every point pair of a selected patch pair; this module turns those
scores into log matching probabilities over an augmented (K+1, L+1) matrix whose last row and column
are "dustbins" that absorb points without a partner.

Marginals follow GeoTransformer exactly. With ``n_r`` valid rows and ``n_c`` valid columns of a
batch item and ``norm = -log(n_r + n_c)``:

* ``log_mu`` (rows): ``norm`` for each valid row, ``log(n_c) + norm`` for the dustbin row,
  ``-inf`` for invalid rows;
* ``log_nu`` (columns): ``norm`` for each valid column, ``log(n_r) + norm`` for the dustbin
  column, ``-inf`` for invalid columns;

and the result is shifted by ``-norm`` so that each valid row of ``exp(output)`` sums to 1 and the
dustbin row sums to ``n_c`` (columns likewise, dustbin column ``n_r``).

Export notes: the iteration count is a fixed Python loop (unrolled by the exporter), masking uses
``torch.where`` rather than in-place ``masked_fill_`` on views, and every helper tensor is derived
from the inputs so the module runs on whatever device/dtype the scores have.
"""

from __future__ import annotations

import torch
from torch import nn

from dinoreg_edge.errors import ConfigError, InputError


class SinkhornInputError(InputError):
    """Raised when the scores or masks given to the Sinkhorn layer have the wrong shape or dtype."""


class LearnableLogOptimalTransport(nn.Module):
    """Log-domain Sinkhorn with a learnable dustbin score ``alpha``.

    Args:
        num_iterations: number of Sinkhorn (row, column) normalisation rounds; fixed at
            construction so the exported graph has a static structure (GeoTransformer: 100).
        inf: the magnitude used in place of infinity for masked entries. A large finite value
            (not ``float('inf')``) keeps ``logsumexp`` over fully masked rows finite.
    """

    def __init__(self, num_iterations: int = 100, inf: float = 1e12) -> None:
        super().__init__()
        if int(num_iterations) < 1:
            raise ConfigError(f"num_iterations must be a positive integer, got {num_iterations!r}")
        if not inf > 0:
            raise ConfigError(f"inf must be a positive number, got {inf!r}")
        self.num_iterations = int(num_iterations)
        self.inf = float(inf)
        # Score given to every point <-> dustbin pair; learned (SuperGlue's "alpha", init 1.0).
        self.alpha = nn.Parameter(torch.tensor(1.0))

    def extra_repr(self) -> str:
        return f"num_iterations={self.num_iterations}, inf={self.inf:g}"

    @staticmethod
    def _check_inputs(scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor) -> None:
        if scores.dim() != 3:
            raise SinkhornInputError(f"scores must be (B, K, L), got a tensor of shape {tuple(scores.shape)}")
        if not scores.is_floating_point():
            raise SinkhornInputError(f"scores must be a floating tensor, got dtype {scores.dtype}")
        b, k, l = scores.shape
        if tuple(row_masks.shape) != (b, k):
            raise SinkhornInputError(
                f"row_masks must be (B, K) = {(b, k)} to match scores, got {tuple(row_masks.shape)}"
            )
        if tuple(col_masks.shape) != (b, l):
            raise SinkhornInputError(
                f"col_masks must be (B, L) = {(b, l)} to match scores, got {tuple(col_masks.shape)}"
            )
        if row_masks.dtype != torch.bool or col_masks.dtype != torch.bool:
            raise SinkhornInputError(
                f"row_masks and col_masks must be bool tensors, got {row_masks.dtype} and {col_masks.dtype}"
            )

    def _augment(self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor):
        """(B, K+1, L+1) dustbin-augmented, masked scores; log marginals (B, K+1), (B, L+1); norm (B, 1)."""
        neg_inf = torch.full_like(scores[:, :1, :1], -self.inf)  # (B, 1, 1), scores' dtype/device
        alpha = self.alpha.to(scores.dtype)

        # Padded masks mark *invalid* entries; the dustbin row/column is always valid.
        dustbin_flag = torch.zeros_like(row_masks[:, :1])  # (B, 1) False
        invalid_rows = torch.cat([~row_masks, dustbin_flag], dim=1)  # (B, K+1)
        invalid_cols = torch.cat([~col_masks, dustbin_flag], dim=1)  # (B, L+1)
        invalid_pairs = invalid_rows.unsqueeze(2) | invalid_cols.unsqueeze(1)  # (B, K+1, L+1)

        # Augment with the dustbin column and row, all scored alpha (dustbin-dustbin included).
        dustbin_col = torch.zeros_like(scores[:, :, :1]) + alpha  # (B, K, 1)
        padded = torch.cat([scores, dustbin_col], dim=2)  # (B, K, L+1)
        dustbin_row = torch.zeros_like(padded[:, :1, :]) + alpha  # (B, 1, L+1)
        padded = torch.cat([padded, dustbin_row], dim=1)  # (B, K+1, L+1)
        padded = torch.where(invalid_pairs, neg_inf, padded)

        num_valid_rows = row_masks.to(scores.dtype).sum(dim=1, keepdim=True)  # (B, 1)
        num_valid_cols = col_masks.to(scores.dtype).sum(dim=1, keepdim=True)  # (B, 1)
        norm = -torch.log(num_valid_rows + num_valid_cols)  # (B, 1)

        # log_mu: mass norm per valid row, n_c * e^norm on the dustbin row, none on invalid rows.
        log_mu = torch.cat([norm.expand_as(scores[:, :, 0]), torch.log(num_valid_cols) + norm], dim=1)
        log_mu = torch.where(invalid_rows, neg_inf[:, :, 0], log_mu)  # (B, K+1)
        log_nu = torch.cat([norm.expand_as(scores[:, 0, :]), torch.log(num_valid_rows) + norm], dim=1)
        log_nu = torch.where(invalid_cols, neg_inf[:, :, 0], log_nu)  # (B, L+1)

        return padded, log_mu, log_nu, norm

    def forward_scaling(
        self, scores: torch.Tensor, row_masks: torch.Tensor, col_masks: torch.Tensor, absorb_every: int = 20
    ) -> torch.Tensor:
        """The same iterations as :meth:`forward` in the exp ("scaling") domain, for inference graphs.

        Log-domain Sinkhorn costs two ``logsumexp`` passes over the (B, K+1, L+1) matrix per
        iteration (an ``exp`` per entry each time). In the scaling form each iteration is two batched
        matrix-vector products on ``Kmat = exp(Z + u + v - m)``:

            a = mu / (Kmat b),  b = nu / (Kmat^T a),  log P = Z + u + v - m + log a + log b,

        the same iterates as the log domain up to rounding. Every ``absorb_every`` iterations the
        scalings are absorbed into the log potentials (``u += log a - m``, ``v += log b``) and the kernel
        is rebuilt, so ``a`` and ``b`` never drift far from 1 (stabilised scaling; large score ranges do
        not overflow float32). ``m`` is each row's maximum, which gives every valid row an entry of 1;
        every valid column has one too (its dustbin-row entry), so no valid row or column underflows to
        all zeros. Invalid rows and columns have zero mass and are guarded against 0 / 0.

        Args/returns: as :meth:`forward` (masks required).
        """
        padded, log_mu, log_nu, norm = self._augment(scores, row_masks, col_masks)
        mu, nu = torch.exp(log_mu).unsqueeze(2), torch.exp(log_nu).unsqueeze(2)  # (B, K+1, 1), (B, L+1, 1)
        tiny = torch.finfo(scores.dtype).tiny
        u = torch.zeros_like(mu)  # (B, K+1, 1) absorbed row log potential
        v = torch.zeros_like(nu).transpose(1, 2)  # (B, 1, L+1) absorbed column log potential
        done = 0
        while done < self.num_iterations:  # fixed count: unrolled identically by the exporter
            shifted = padded + u + v
            row_max = shifted.max(dim=2, keepdim=True).values
            kernel = torch.exp(shifted - row_max)  # masked cells: exp(-1e12 - m) = 0
            kernel_t = kernel.transpose(1, 2)
            a, b = torch.ones_like(mu), torch.ones_like(nu)
            for _ in range(min(absorb_every, self.num_iterations - done)):
                a = mu / torch.clamp(torch.bmm(kernel, b), min=tiny)
                b = nu / torch.clamp(torch.bmm(kernel_t, a), min=tiny)
            done += absorb_every
            u = u - row_max + torch.log(torch.clamp(a, min=tiny))
            v = v + torch.log(torch.clamp(b, min=tiny)).transpose(1, 2)
        out = padded + u + v
        # invalid rows / columns: the same "about -inf" value the log-domain form gives
        invalid = padded <= -self.inf / 2
        return torch.where(invalid, padded, out) - norm.unsqueeze(2)

    def forward(
        self,
        scores: torch.Tensor,
        row_masks: torch.Tensor | None = None,
        col_masks: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Log matching probabilities with dustbins.

        Args:
            scores: (B, K, L) float pair scores (GeoTransformer: feature dot products / sqrt(C)).
            row_masks: (B, K) bool, True for real (non-padding) rows; None means all valid.
            col_masks: (B, L) bool, True for real columns; None means all valid.

        Returns:
            (B, K+1, L+1) log matching probabilities (row K and column L are the dustbins).
            Entries in invalid rows/columns are finite, about ``-inf`` (i.e. -1e12).
        """
        # Shape checks are static under tracing; skip them there to keep the trace warning-free.
        checking = not (torch.jit.is_tracing() or torch.onnx.is_in_onnx_export())
        if checking and scores.dim() != 3:
            raise SinkhornInputError(f"scores must be (B, K, L), got a tensor of shape {tuple(scores.shape)}")
        if row_masks is None:
            row_masks = torch.ones_like(scores[:, :, 0], dtype=torch.bool)
        if col_masks is None:
            col_masks = torch.ones_like(scores[:, 0, :], dtype=torch.bool)
        if checking:
            self._check_inputs(scores, row_masks, col_masks)

        padded, log_mu, log_nu, norm = self._augment(scores, row_masks, col_masks)
        u = torch.zeros_like(log_mu)
        v = torch.zeros_like(log_nu)
        for _ in range(self.num_iterations):  # fixed count: unrolled identically by the exporter
            u = log_mu - torch.logsumexp(padded + v.unsqueeze(1), dim=2)
            v = log_nu - torch.logsumexp(padded + u.unsqueeze(2), dim=1)

        # Undo the 1/(n_r + n_c) scaling so valid rows/columns carry unit mass.
        return padded + u.unsqueeze(2) + v.unsqueeze(1) - norm.unsqueeze(2)
