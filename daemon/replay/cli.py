"""``skynav replay``: recognise the dataset's kind and run the matching replay.

* a skylight session folder (``session.json``) or a folder of such sessions -> E1 (skylight_eval);
* a Nordland folder (``summer/`` and ``winter/``) or a generic recording (``frames.csv``) -> E2/E3
  (image_replay).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..config import ConfigError
from ..config import load as load_config
from .dataset_errors import DatasetError

log = logging.getLogger("skynav.replay")


def dataset_kind(path: Path) -> str:
    """"skylight" | "images"; raises DatasetError naming what was expected."""
    if not path.exists():
        raise DatasetError(path, "no such dataset")
    if (path / "session.json").is_file() or any(path.glob("*/session.json")):
        return "skylight"
    nordland = (path / "summer").is_dir() and (path / "winter").is_dir()
    if (path / "frames.csv").is_file() or nordland:
        return "images"
    raise DatasetError(path, "not a dataset: expected session.json (skylight), summer/ and winter/ "
                             "(Nordland) or frames.csv (generic recording)")


def replay(args: argparse.Namespace) -> int:
    path = Path(args.dataset)
    try:
        kind = dataset_kind(path)
        if kind == "skylight":
            from .skylight_eval import run_skylight

            metrics = run_skylight(path, args.out, seed=args.seed, skip_bad=args.skip_bad,
                                   max_rows=args.limit, progress=True)
        else:
            from .image_replay import build_params, run_image_replay

            if args.config:
                params = load_config(args.config).model
                if args.template:
                    params = params.with_changes(template_kind=args.template)
            else:  # the dataset's profile (e.g. Nordland's camera and spacing)
                params = build_params(path, args.mode, None, args.template, [])
            from .image_replay import is_nordland_dataset, sensors_from_names

            sensors = (sensors_from_names(getattr(args, "odometer", "rover"),
                                          getattr(args, "compass", "e1"))
                       if is_nordland_dataset(path) else None)
            metrics = run_image_replay(path, args.out, mode=args.mode, params=params,
                                       seed=args.seed, skip_bad=args.skip_bad, limit=args.limit,
                                       vary_speed_seed=getattr(args, "vary_speed", None),
                                       seqslam=not getattr(args, "no_seqslam", False),
                                       case=getattr(args, "case", "standard"), sensors=sensors)
    except DatasetError as exc:
        log.error("%s", exc)
        return 2
    except ConfigError:
        raise
    keys = [k for k in ("heading_median_deg", "heading_p95_deg", "valid_fraction",
                        "false_valid_fraction", "vt_cross_r1", "vt_cross_recall_at_p99",
                        "vt_cross_precision", "vt_cross_recall", "nodes_per_km",
                        "vt_match_ms_median", "ate_rms_m", "loop_closures", "false_loops",
                        "relocalizations", "false_relocalizations", "false_loops_per_1000km",
                        "frames")
            if k in metrics]
    for k in keys:
        print(f"{k}: {metrics[k]}")
    print(f"written to {args.out}")
    return 0
