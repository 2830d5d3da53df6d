"""``ppsr phantom``: write a synthetic patient's two CT series (expiration, inhalation).

Usage::

    ppsr phantom OUTDIR [--scenario clinical] [--voxel-mm 0.8,0.8,1.25] [--noise-hu 20]
                        [--seed N] [--random-pose] [--json]

OUTDIR receives ``expiration/`` and ``inhalation/`` (DICOM CT, one file per slice),
``ground_truth.json`` (marker M's balls, M2 and the focus in the CT frame, LPS metres, the
joint positions of the scan and ``T_robot_ct``) and ``lesion.mrk.json`` (the focus per scan,
a 3D Slicer markups file). See ``ppsr_core/ct/phantom.py`` and ``docs/ct.md``.
"""

from __future__ import annotations

import argparse

from ppsr_cli._io import print_json
from ppsr_core.errors import InvalidInputError


def _floats(text: str, n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InvalidInputError(
            f"{name} must be {n} comma-separated numbers, got {text!r}"
        ) from None
    if len(out) != n:
        raise InvalidInputError(f"{name} must be {n} comma-separated numbers, got {text!r}")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``phantom`` options."""
    parser.add_argument("outdir", metavar="OUTDIR", help="folder to write the two series into")
    parser.add_argument("--scenario", choices=("clinical",), default="clinical")
    parser.add_argument(
        "--voxel-mm",
        default="0.8,0.8,1.25",
        metavar="DX,DY,DZ",
        help="column step, row step, slice step [mm] (default 0.8,0.8,1.25)",
    )
    parser.add_argument("--noise-hu", type=float, default=20.0, help="noise sigma [HU] (20)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise (and pose)")
    parser.add_argument(
        "--random-pose", action="store_true", help="perturb the robot pose (marker M) by seed"
    )
    parser.add_argument("--json", action="store_true", help="print the ground truth as JSON")


def run(args: argparse.Namespace) -> int:
    """Write the phantom and print where it went."""
    from ppsr_core.ct.phantom import make_phantom, write_phantom

    voxel = _floats(args.voxel_mm, 3, "--voxel-mm")
    ph = make_phantom(
        voxel_mm=voxel,  # type: ignore[arg-type]
        noise_hu=args.noise_hu,
        seed=args.seed,
        random_pose=args.random_pose,
    )
    truth = write_phantom(args.outdir, ph)
    if args.json:
        print_json(truth)
        return 0
    q = ",".join(f"{v:.9f}" for v in truth["joint_positions_rad"])
    for phase in ("expiration", "inhalation"):
        s = truth["series"][phase]
        print(
            f"{args.outdir}/{phase}: {s['shape'][0]} slices of {s['shape'][2]} x "
            f"{s['shape'][1]}, voxel {s['voxel_mm']} mm, series {s['series_uid']}"
        )
    print(f"{args.outdir}/ground_truth.json, {args.outdir}/lesion.mrk.json")
    print(
        f"try: ppsr plan --ct-expiration {args.outdir}/expiration --ct-inhalation "
        f"{args.outdir}/inhalation --focus {args.outdir}/lesion.mrk.json --joints={q}"
    )
    return 0
