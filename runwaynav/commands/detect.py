"""``runwaynav detect``: run the threshold-marker detector on image files."""
from __future__ import annotations

import argparse


def register(sub) -> None:
    d = sub.add_parser("detect", help="detect the threshold marker in images (vision front-end)")
    d.add_argument("images", nargs="+", metavar="IMAGE", help="image files (PNG, JPEG, ...)")
    d.add_argument("--camera", required=True, help="built-in camera name or camera TOML file")
    d.add_argument("--marker", required=True, help="built-in marker name or marker TOML file")
    d.add_argument("--json", action="store_true",
                   help="print one JSON object per image, one per line")
    d.add_argument("--overlay", metavar="DIR", default=None,
                   help="write each image with the detection drawn to DIR/<name>_overlay.png")
    d.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    import cv2

    from datasets.camera import load_camera
    from datasets.errors import DatasetError
    from datasets.runway import load_marker
    from datasets.video import read_image
    from vision import Detection, MarkerDetector
    from vision.report import detection_json, draw_overlay

    camera = load_camera(args.camera)
    marker = load_marker(args.marker)
    detector = MarkerDetector(camera, marker)
    overlay_dir = Path(args.overlay) if args.overlay else None
    if overlay_dir is not None:
        overlay_dir.mkdir(parents=True, exist_ok=True)
    status = 0
    for path in args.images:
        # the codec's complaints (a damaged JPEG decodes with part of the picture wrong) are
        # reported on the image's line, not printed to stderr by libjpeg / libpng
        try:
            decoded = read_image(path)
            image, warnings = decoded.image, decoded.warnings
        except DatasetError as exc:
            image, warnings, problem = None, (), exc.reason
        t0 = time.perf_counter()
        if image is None:
            det = Detection.rejected(f"unreadable image: {path!r}: {problem}", marker.n_bars)
            status = 1
        else:
            det = detector.detect(image)
        elapsed_ms = (time.perf_counter() - t0) * 1e3
        note = f" [decoded with warnings: {'; '.join(warnings)}]" if warnings else ""
        if args.json:
            line = detection_json(path, det, elapsed_ms)
            line["warnings"] = list(warnings)
            print(json.dumps(line, allow_nan=False), flush=True)
        elif det.detected:
            x, y, z = det.p_CinR_m
            print(f"{path}: detected, camera at X_R {x:+.2f} m, altitude {-y:.2f} m, "
                  f"distance {-z:.2f} m; {det.n_bars}/{marker.n_bars} bars, cost {det.cost:.3f}, "
                  f"{elapsed_ms:.1f} ms{note}", flush=True)
        else:
            print(f"{path}: not detected: {det.reason} ({elapsed_ms:.1f} ms){note}", flush=True)
        if overlay_dir is not None and image is not None:
            out = overlay_dir / f"{Path(path).stem}_overlay.png"
            if not cv2.imwrite(str(out), draw_overlay(image, camera, det)):
                print(f"{path}: could not write the overlay {out}", flush=True)
                status = 1
    return status
