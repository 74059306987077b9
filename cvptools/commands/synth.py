"""``cvptools synth``: write synthetic scenes with exact ground truth (MVSNet or DTU layout)."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

__all__ = ["register", "run", "parse_size"]

_SIZE = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` into ``(width, height)``; ValueError naming ``--size`` otherwise."""
    m = _SIZE.match(text)
    if not m:
        raise ValueError(f"--size must look like 160x128 (WxH in pixels), got {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if w < 1 or h < 1:
        raise ValueError(f"--size must be positive, got {text!r}")
    return w, h


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "synth",
        help="write synthetic scenes with exact ground truth",
        description=(
            "Render procedural DTU-like scenes (textured boxes, spheres, height fields; "
            "49-camera rig; units mm) with exact depth maps, masks, cameras, view pairs and a "
            "GT point cloud. --layout mvsnet writes one folder per scene, OUT/scene_SEED/ "
            "(images/, cams/, depths/, masks/, pair.txt, points.ply, scene.json); "
            "--layout dtu writes the DTU training layout (Cameras/, Rectified/, Depths/) "
            "with one rig shared by all scans."
        ),
    )
    p.add_argument("out", metavar="OUT", help="output folder (created)")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes (default 1)")
    p.add_argument("--size", default="160x128",
                   help="image size WxH in pixels (default 160x128); with --layout dtu the "
                        "depth-map size, images are --image-scale times larger")
    p.add_argument("--seed", type=int, default=None,
                   help="first scene seed, the next scenes take the following seeds (default: "
                        "the first seed of --split, or of the test split)")
    p.add_argument("--views", type=int, default=49, help="cameras per scene (default 49)")
    p.add_argument("--layout", choices=("mvsnet", "dtu"), default="mvsnet",
                   help="output layout (default mvsnet)")
    p.add_argument("--split", choices=("train", "val", "test"), default=None,
                   help="seed range the scenes must come from (train 0-9999, val 10000-10999, "
                        "test 20000-20999); --layout dtu defaults to train")
    p.add_argument("--rig-seed", type=int, default=None,
                   help="camera-rig seed (mvsnet default: the scene seed; dtu default 0, shared)")
    p.add_argument("--point-spacing", type=float, default=0.5,
                   help="GT point-cloud grid spacing in mm, 0 skips the cloud (default 0.5; "
                        "mvsnet layout only)")
    p.add_argument("--supersample", type=int, default=2,
                   help="anti-aliasing samples per pixel and axis, 1 disables (default 2)")
    p.add_argument("--image-scale", type=int, default=4,
                   help="dtu layout: image size / depth-map size (default 4: 640x512 images "
                        "for 160x128 depths, like DTU; 1 is 16x cheaper)")
    p.add_argument("--lights", type=int, default=7,
                   help="dtu layout: light conditions per scan (default 7)")
    p.add_argument("--no-light-variation", action="store_true",
                   help="mvsnet layout: one light for every view (default: varies per view)")
    p.add_argument("--device", default=None, help="torch device to render on (default cpu)")
    p.set_defaults(func=run)


def _seeds(args) -> list[int]:
    from cvptools.data.synthetic import SPLIT_SEEDS, TEST_SEEDS

    split = args.split or ("train" if args.layout == "dtu" else None)
    rng = SPLIT_SEEDS[split] if split else TEST_SEEDS
    first = rng.start if args.seed is None else args.seed
    seeds = list(range(first, first + args.scenes))
    if split and not (seeds[0] in rng and seeds[-1] in rng):
        raise ValueError(f"--seed {first} with --scenes {args.scenes} leaves the {split} seed "
                         f"range {rng.start}-{rng.stop - 1}")
    if seeds[0] < 0:
        raise ValueError(f"--seed must be >= 0, got {first}")
    return seeds


def run(args: argparse.Namespace) -> int:
    width, height = parse_size(args.size)
    if args.scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {args.scenes}")
    if args.views < 1:
        raise ValueError(f"--views must be >= 1, got {args.views}")
    if args.supersample < 1:
        raise ValueError(f"--supersample must be >= 1, got {args.supersample}")
    if args.point_spacing < 0:
        raise ValueError(f"--point-spacing must be >= 0 mm, got {args.point_spacing}")
    if args.image_scale < 1 or args.lights < 1:
        raise ValueError("--image-scale and --lights must be >= 1")
    seeds = _seeds(args)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"OUT exists and is not a folder: {out}")

    from tqdm.auto import tqdm

    from cvptools.data.synthetic import SPLIT_SEEDS, make_dataset, make_scene, write_scene

    if args.layout == "dtu":
        split = args.split or "train"
        make_dataset(out, len(seeds), split, width, height,
                     seed_offset=seeds[0] - SPLIT_SEEDS[split].start, num_views=args.views,
                     image_scale=args.image_scale,
                     rig_seed=0 if args.rig_seed is None else args.rig_seed,
                     supersample=args.supersample, num_lights=args.lights, device=args.device,
                     progress=True)
        print(f"wrote {len(seeds)} scans ({split}, seeds {seeds[0]}-{seeds[-1]}) to {out}")
        return 0
    spacing = args.point_spacing if args.point_spacing > 0 else None
    for seed in tqdm(seeds, desc="synth", unit="scene"):
        scene = make_scene(seed, width, height, args.views, args.device, rig_seed=args.rig_seed,
                           supersample=args.supersample,
                           light_variation=not args.no_light_variation, point_spacing=spacing)
        write_scene(out / f"scene_{seed:05d}", scene)
    print(f"wrote {len(seeds)} scenes (seeds {seeds[0]}-{seeds[-1]}) to {out}")
    return 0
