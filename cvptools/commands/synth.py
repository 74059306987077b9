"""``cvptools synth``: write synthetic scenes with exact ground truth (MVSNet or DTU layout)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cvptools.commands._common import parse_size

__all__ = ["register", "run"]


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
            "with one rig shared by all scans. Cost: the defaults (49 views, a 0.5 mm GT "
            "cloud of about 0.5 million points, 20 MB per scene) take about 30 s of CPU time "
            "per 160x128 scene, 30-110 s of wall time on 2 shared cores; --views 10 "
            "--point-spacing 1 takes about half of that and is enough for `cvptools "
            "reconstruct`. A bar counts the rendered views."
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
    p.add_argument("--views", type=int, default=49,
                   help="cameras per scene (default 49, like DTU; rendering time grows "
                        "linearly with it)")
    p.add_argument("--layout", choices=("mvsnet", "dtu"), default="mvsnet",
                   help="output layout (default mvsnet)")
    p.add_argument("--split", choices=("train", "val", "test"), default=None,
                   help="seed range the scenes must come from (train 0-9999, val 10000-10999, "
                        "test 20000-20999); --layout dtu defaults to train")
    p.add_argument("--rig-seed", type=int, default=None,
                   help="camera-rig seed (mvsnet default: the scene seed; dtu default 0, shared)")
    p.add_argument("--point-spacing", type=float, default=0.5,
                   help="GT point-cloud grid spacing in mm, 0 skips the cloud (default 0.5, "
                        "about 0.5 million points; the point count and time grow with "
                        "1 / spacing^2; mvsnet layout only)")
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
    p.add_argument("--quiet", action="store_true", help="no progress bar")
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

    from cvptools.data.synthetic import SPLIT_SEEDS, make_dataset

    if args.layout == "dtu":
        split = args.split or "train"
        make_dataset(out, len(seeds), split, width, height,
                     seed_offset=seeds[0] - SPLIT_SEEDS[split].start, num_views=args.views,
                     image_scale=args.image_scale,
                     rig_seed=0 if args.rig_seed is None else args.rig_seed,
                     supersample=args.supersample, num_lights=args.lights, device=args.device,
                     progress=not args.quiet)
        print(f"wrote {len(seeds)} scans ({split}, seeds {seeds[0]}-{seeds[-1]}) to {out}")
        return 0
    written = _write_scenes(args, out, seeds, width, height)
    what = "scene" if len(written) == 1 else "scenes"
    print(f"wrote {len(written)} {what} (seeds {seeds[0]}-{seeds[-1]}):")
    for path in written:
        print(f"  {path}")
    return 0


#: What the bar shows during each stage of a scene (see ``make_scene``'s ``progress``).
_STAGES = {"build": "building objects and textures", "render": "rendering",
           "pairs": "choosing view pairs", "points": "GT point cloud", "write": "writing"}


def _write_scenes(args, out: Path, seeds: list[int], width: int, height: int) -> list[Path]:
    """Render and write the mvsnet-layout scenes under one bar counting rendered views."""
    from tqdm.auto import tqdm

    from cvptools.data.synthetic import make_scene, write_scene

    spacing = args.point_spacing if args.point_spacing > 0 else None
    written = []
    with tqdm(total=len(seeds) * args.views, desc="synth", unit="view",
              disable=args.quiet) as bar:
        for i, seed in enumerate(seeds):
            name = f"scene_{seed:05d}"
            offset = i * args.views

            def report(stage: str, done: int, total: int, name: str = name,
                       offset: int = offset) -> None:
                if stage == "render":
                    bar.update(offset + done - bar.n)
                bar.set_postfix_str(f"{name}: {_STAGES[stage]}")

            scene = make_scene(seed, width, height, args.views, args.device,
                               rig_seed=args.rig_seed, supersample=args.supersample,
                               light_variation=not args.no_light_variation,
                               point_spacing=spacing, progress=report)
            report("write", 0, 1)
            written.append(write_scene(out / name, scene))
        bar.set_postfix_str("")
    return written
