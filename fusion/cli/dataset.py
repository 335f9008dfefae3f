"""``rhinous dataset FRAMES_DIR --labels LABELS --out DIR``: the blur-filtered SfM image set for
the wire-driven arm (thesis Section 5.2); needs OpenCV (extra ``vision``), imported when it runs."""

from __future__ import annotations

from pathlib import Path

from ._paths import usable_out


def run(args) -> int:
    """``rhinous dataset``: drop transition-motion and blurred images, write a COLMAP-ready folder."""
    from acquisition.files import claim_output_dir
    from robots.vision.dataset import create_dataset
    usable_out(args.out, "dir")
    od = claim_output_dir(args.out, command="dataset", force=args.force)
    for name in ("images", "image_list.txt", "selection.csv"):
        od.file(name)

    decisions = create_dataset(args.frames_dir, args.labels, args.out, fps=args.fps, threshold=args.threshold,
                               settle_time=args.settle)
    kept = sum(d.kept for d in decisions)
    trans = sum(d.reason.startswith("transition") for d in decisions)
    blur = sum(d.reason.startswith("blurred") for d in decisions)
    print(f"rhinous dataset: kept {kept} of {len(decisions)} images ({trans} transition, {blur} blurred dropped); "
          f"COLMAP folder {Path(args.out) / 'images'}")
    return 0


def register(subparsers) -> None:
    """Add ``rhinous dataset`` to the command line."""
    d = subparsers.add_parser("dataset", help="blur-filtered SfM dataset for the wire-driven arm",
                              description="Drop transition-motion images and blurred images in the settling "
                                          "windows; write a COLMAP-ready folder (thesis Section 5.2).")
    d.add_argument("frames_dir")
    d.add_argument("--labels", required=True, help="CSV kind,t_start,t_end of the arm's motions")
    d.add_argument("--out", required=True)
    d.add_argument("--force", action="store_true", help="replace files in an --out folder rhinous dataset did not create")
    d.add_argument("--fps", type=float, default=10.0, help="frame rate when the folder has no times.csv")
    d.add_argument("--threshold", type=float, default=0.5, help="largest blur degree D kept (default 0.5)")
    d.add_argument("--settle", type=float, default=1.0, help="settling window at each motion end, s")
    d.set_defaults(func=run)
