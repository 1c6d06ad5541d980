"""The padded steps of a training batch: which (T, B) steps are real, and the mean over them.

Episodes shorter than a window are padded, not dropped (crispdrive.data.dataset, `pad_short`); the batch then
carries the real steps' flags under `STEP_VALID`, and every term of L_w is a mean over those steps only.
"""

from __future__ import annotations

from torch import Tensor

from ..data.timescale import STEP_VALID


def masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    """Mean of x (T, B) over the steps `mask` (T, B) marks real (padded windows, data.dataset pad_short); the plain
    mean without a mask."""
    if mask is None:
        return x.mean()
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp(min=1.0)


def step_mask(batch: dict) -> Tensor | None:
    """(T, B) float weights of a batch's real steps (the dataset's `_valid`), None when the batch is not padded."""
    v = batch.get(STEP_VALID)
    return None if v is None else v.float().transpose(0, 1)


__all__ = ["masked_mean", "step_mask"]
