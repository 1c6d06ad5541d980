"""Progress bar + TensorBoard scalars of one training stage, in one small object."""

from __future__ import annotations

from pathlib import Path


class StageLog:
    def __init__(self, tb_dir: Path | str, prefix: str, total: int, initial: int, desc: str, unit: str,
                 progress: bool = True):
        from torch.utils.tensorboard import SummaryWriter

        self.tb, self.prefix = SummaryWriter(str(tb_dir)), prefix
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit)

    def log(self, stats: dict[str, float], step: int, **postfix: str) -> None:
        for k, v in stats.items():
            self.tb.add_scalar(f"{self.prefix}/{k}", v, step)
        if self.bar is not None:
            self.bar.update(1)
            if postfix:
                self.bar.set_postfix(**postfix)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.tb.close()
