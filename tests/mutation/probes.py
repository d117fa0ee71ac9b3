"""Mutation probes: small deliberate bugs in the code that decides answers; the suite must catch each one.

Run from the repository root (the package installed editable, as the README says)::

    python tests/mutation/probes.py            # every probe
    python tests/mutation/probes.py dilation   # the probes whose name contains "dilation"

Each probe replaces one piece of source text, runs the tests that should notice, and puts the file
back (also on Ctrl-C).  A probe the tests do not notice is reported as SURVIVED and the command exits 1.
It refuses to touch a file with uncommitted changes, so the restored tree is the committed one.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: (name, file, original text, mutated text, tests that must fail)
PROBES = [
    ("jump threshold 0.25 -> 0.30 D", "tapjump/conventions.py", "JUMP_D = 0.25", "JUMP_D = 0.30",
     ["tests/tracking/test_jumps.py"]),
    ("jump threshold 0.25 -> 0.20 D", "tapjump/conventions.py", "JUMP_D = 0.25", "JUMP_D = 0.20",
     ["tests/tracking/test_jumps.py"]),
    ("tracker's absolute jump test at 0.20 D", "tracking/jumps.py",
     'jumps = cand[broken | (cand["d_D"] >= JUMP_D)].copy()', 'jumps = cand[broken | (cand["d_D"] >= 0.20)].copy()',
     ["tests/tracking/test_jumps.py"]),
    ("cage test removed", "tracking/jumps.py",
     'broken = (cand["neighbours_lost"] + cand["neighbours_gained"]) >= cage_min_change',
     'broken = cand["d_D"] >= 0', ["tests/tracking/test_jumps.py"]),
    ("dilation (1 + eps) -> (1 + eps / 2)", "simulation/simulator/tap.py",
     "state.pos[:, 2] = 1.0 + (state.pos[:, 2] - 1.0) * (1.0 + cfg.eps)",
     "state.pos[:, 2] = 1.0 + (state.pos[:, 2] - 1.0) * (1.0 + cfg.eps / 2)",
     ["tests/simulation/simulator/test_sim_tap.py"]),
    ("dilation pivot at z = 0, not the floor contact", "simulation/simulator/tap.py",
     "state.pos[:, 2] = 1.0 + (state.pos[:, 2] - 1.0) * (1.0 + cfg.eps)",
     "state.pos[:, 2] = state.pos[:, 2] * (1.0 + cfg.eps)", ["tests/simulation/simulator/test_sim_tap.py"]),
    ("height from radius: axial blur not added back", "tracking/height.py",
     "out_r[k] = math.sqrt(R * R + sigma_z_um**2)", "out_r[k] = R", ["tests/tracking/test_detect.py"]),
    ("height from radius: slices shifted half a slice", "tracking/height.py",
     "z = origin_um[0] + voxel_um[0] * np.arange(nz)", "z = origin_um[0] + voxel_um[0] * (np.arange(nz) + 0.5)",
     ["tests/tracking/test_detect.py"]),
    ("Cramer-Rao bound without read noise", "validation/crb.py",
     "var = base.ravel() + params.read_noise_e ** 2", "var = base.ravel()", ["tests/validation/test_crb.py"]),
    ("Cramer-Rao bound without rounding noise", "validation/crb.py",
     "var = var + 1.0 / (12.0 * params.gain ** 2)", "var = var", ["tests/validation/test_crb.py"]),
    ("ISBI beta without the spurious-track term", "validation/isbi.py",
     "beta = (d_dummy - d_pair) / (d_dummy + d_spur)", "beta = (d_dummy - d_pair) / d_dummy",
     ["tests/validation/test_isbi.py"]),
    ("atomic path: temporary left on an exception", "tapjump/files.py",
     "    except BaseException:\n        _remove(tmp)\n        raise\n    _commit(tmp, final)",
     "    except BaseException:\n        raise\n    _commit(tmp, final)", ["tests/core/test_files.py"]),
    ("atomic path: writes in place", "tapjump/files.py",
     '    tmp = final.with_name(f".{final.name}.tmp-{uuid.uuid4().hex[:8]}")', "    tmp = final",
     ["tests/core/test_files.py"]),
    ("atomic bytes: writes in place", "tapjump/files.py",
     'fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")',
     "fd, tmp = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), path", ["tests/core/test_files.py"]),
]


def _clean(path: Path) -> bool:
    out = subprocess.run(["git", "status", "--porcelain", "--", str(path)], cwd=ROOT, capture_output=True, text=True)
    return out.returncode == 0 and out.stdout.strip() == ""


def run_probe(name, rel, old, new, tests) -> bool:
    """Apply one mutation, run ``tests``, restore the file; True when the tests failed (caught)."""
    path = ROOT / rel
    if not _clean(path):
        raise SystemExit(f"{rel} has uncommitted changes: commit or stash them first (the probe rewrites the file)")
    text = path.read_text()
    if text.count(old) != 1:
        raise SystemExit(f"probe {name!r}: the text to mutate is not (once) in {rel}; update tests/mutation/probes.py")
    try:
        path.write_text(text.replace(old, new))
        res = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                             cwd=ROOT, capture_output=True, text=True)
    finally:
        path.write_text(text)
    return res.returncode != 0


def main(argv=None) -> int:
    pick = (argv if argv is not None else sys.argv[1:]) or [""]
    probes = [p for p in PROBES if any(s in p[0] for s in pick)]
    survived = []
    for probe in probes:
        caught = run_probe(*probe)
        print(f"{'caught  ' if caught else 'SURVIVED'}  {probe[0]}  ({probe[1]})", flush=True)
        if not caught:
            survived.append(probe[0])
    print(f"{len(probes) - len(survived)} of {len(probes)} probes caught")
    return 1 if survived else 0


if __name__ == "__main__":
    raise SystemExit(main())
