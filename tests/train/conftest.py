"""Fixtures for the training tests: a tiny synthetic TartanAir-layout scene rendered once."""
from __future__ import annotations

import pytest

from stvo.data.synthetic import SynthConfig, render_sequence, write_tartanair


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """A 24-frame 120x160 handheld room in TartanAir layout (with depth and poses)."""
    out = tmp_path_factory.mktemp("train_scene") / "scene"
    seq = render_sequence(SynthConfig(frames=24, height=120, width=160, seed=11, fps=10.0, noise_sigma=1.0))
    return write_tartanair(seq, out)
