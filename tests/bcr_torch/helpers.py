"""Small builders shared by the control-side tests."""

from __future__ import annotations

from pathlib import Path


def linear_plant_config(folder: Path, name: str, F: str, G: str, runs: int, steps: int,
                        controllers: str) -> Path:
    """Write an indirect experiment TOML for the linear plant ``F``, ``G`` (TOML matrices),
    process noise std 0.01, costs Q = R = I; return its path."""
    path = folder / f"{name}.toml"
    path.write_text(f'name = "{name}"\nkind = "indirect"\nruns = {runs}\nsteps = {steps}\n'
                    f'controllers = {controllers}\n[plant]\ntype = "linear"\n'
                    f'F = {F}\nG = {G}\nnoise_std = 0.01\n[cost]\nQ = 1.0\nR = 1.0\n')
    return path
