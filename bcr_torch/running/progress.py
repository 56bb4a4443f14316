"""The one progress bar of the library (tqdm): runs, sweeps and the simulator use it alike."""

from __future__ import annotations

__all__ = ["progress_bar"]


def progress_bar(total: int, desc: str | None = None, unit: str = "step", initial: int = 0,
                 quiet: bool = False, notebook: bool = False):
    """A tqdm bar that refreshes at most twice a second and leaves no line behind when it is a
    step bar, or None when ``quiet``. ``notebook``: tqdm's auto flavour (a widget under
    Jupyter)."""
    if quiet:
        return None
    if notebook:
        from tqdm.auto import tqdm
    else:
        from tqdm import tqdm
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, leave=unit != "step",
                mininterval=0.5)
