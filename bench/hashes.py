"""Fingerprints of the sweeps of shipped configs: run before and after a speed change, which
must leave every stored value as it was (bit for bit).

    python bench/hashes.py

Measures demo, resonance, cd-nominal-3mN and cd-linear-low into a temporary folder and
prints one sha256 (first 16 hex digits) per sweep over every dataset of its group (names
and bytes; strings as fixed-width bytes), walked link by link in name order. The runs are
deterministic (seeded simulators). The fingerprints are of the measured values: the axis
datasets that only label dimensions (``sinelab.data.store.AXIS_DATASETS``: harmonic,
channel_a, channel_b, noise_floor/channel) and the NeXus hard links
``responses/<R>/frequency_hz`` (the sweep's own ``frequency_hz`` again) are left out, so a
file written before they existed gives the same fingerprint.
"""

from __future__ import annotations

import hashlib
import tempfile
from pathlib import Path

import h5py
import numpy as np

from sinelab.data import shipped_path
from sinelab.data.store import AXIS_DATASETS
from sinelab.sweep.config import load_config
from sinelab.sweep.measure import run_config

CONFIGS = ("demo.toml", "resonance.toml", "cd-nominal-3mN.toml", "cd-linear-low.toml")


def fingerprint(path: Path) -> str:
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        g = f["sweeps"][list(f["sweeps"])[0]]

        def visit(name, _link):
            obj = g[name]
            parts = name.split("/")
            if (not isinstance(obj, h5py.Dataset) or name in AXIS_DATASETS
                    or (len(parts) == 3 and parts[0] == "responses"
                        and parts[2] == "frequency_hz")):
                return
            v = obj[()]
            h.update(name.encode())
            h.update(v.astype("S32").tobytes() if v.dtype.kind == "O"
                     else np.ascontiguousarray(v).tobytes())

        g.visititems_links(visit)
    return h.hexdigest()[:16]


def main():
    folder = Path(tempfile.mkdtemp())
    for name in CONFIGS:
        out = folder / f"{name}.h5"
        run_config(load_config(shipped_path(f"examples/{name}")), out)
        print(f"{name:<22} {fingerprint(out)}")


if __name__ == "__main__":
    main()
