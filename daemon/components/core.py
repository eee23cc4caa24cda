"""The navigation core on camera frames (:mod:`skynav.core_runner`), with the map file.

Shared with later builders: ``core`` (the :class:`CoreRunner`; an output that answers map queries
adds its consumer of the map snapshots with ``add_map_listener``).
"""

from __future__ import annotations

from ..component import Component
from ..core.navigator import HeadingInput
from ..core_runner import CoreRunner
from ..heading_filter import HeadingFilter
from ..map_store import default_spill_dirs
from ..registry import BuildContext, register
from ..time_source import TimeSource


@register("core", order=30)
def build(ctx: BuildContext) -> list[Component]:
    cfg = ctx.cfg
    heading: HeadingFilter = ctx.shared["heading"]
    time_source: TimeSource = ctx.shared["time"]

    def heading_at(t_mono: float) -> HeadingInput:
        h, var, valid, _ = heading.estimate(t_mono)
        return HeadingInput(h, var, valid) if valid else HeadingInput()

    map_path = cfg.map.path  # the configuration joined a relative path to the state directory
    # a journal of rows a full disk refused at shutdown: the configured directory, else a RAM
    # one (the unit's runtime directory; outside systemd this user's), then beside the map
    spill = ([cfg.map.spill_dir, map_path.parent] if cfg.map.spill_dir is not None
             else default_spill_dirs(map_path.parent))
    runner = CoreRunner(
        ctx.bus,
        cfg.model,
        map_path,
        cfg.vehicle.name,
        spill_dirs=spill,
        max_pending_rows=cfg.map.max_pending_rows,
        heading_at=heading_at,
        unix_time=time_source.unix_time,
        on_fatal=ctx.on_fatal,
    )
    runner.open_map()  # a bad map file is a start-up error, before any device is opened
    ctx.shared["core"] = runner
    return [runner]
