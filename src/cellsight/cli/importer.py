"""``cellsight import ...``: recordings of other tools -> frame folders v1."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cellsight.cli.common import check_outputs, output_dir, output_errors, progress, say
from cellsight.core.errors import UsageError

if TYPE_CHECKING:
    from cellsight.io.rosbag import RosbagImport

app = typer.Typer(help="Import recordings of other tools as frame folders.", no_args_is_help=True)


def _frame_name(n: int) -> str:
    return f"{n:06d}"


def _write_all(bag: RosbagImport, out: Path, created: bool) -> None:
    """Write every frame of ``bag`` into a staging folder inside ``out``, then move them in:
    a failure part-way leaves ``out`` as it was (and removes it when this command created it)."""
    from cellsight.core.frame import save_frame

    staging = Path(tempfile.mkdtemp(prefix=".import-", dir=out))
    ok = False
    try:
        for n, (frame, _) in enumerate(progress(bag.frames(), len(bag), "importing frames")):
            save_frame(frame, staging / _frame_name(n))
        for n in range(len(bag)):
            (staging / _frame_name(n)).rename(out / _frame_name(n))
        ok = True
    finally:
        shutil.rmtree(staging, ignore_errors=True)
        if not ok and created and not any(out.iterdir()):
            out.rmdir()


@app.command("rosbag")
def rosbag(
    bag: Path = typer.Argument(..., help="ROS 2 bag folder (metadata.yaml), a .mcap / .db3 file or a ROS 1 .bag."),
    out: Path = typer.Option(..., "--out", help="Output folder; pair i goes to OUT/{i:06d}/ (frame folder v1)."),
    rgb_topic: str | None = typer.Option(None, "--rgb-topic", help="Colour image topic (default: detected)."),
    depth_topic: str | None = typer.Option(None, "--depth-topic", help="Depth image topic (default: detected)."),
    info_topic: str | None = typer.Option(None, "--info-topic", help="CameraInfo topic (default: detected)."),
    every: int = typer.Option(1, "--every", min=1, help="Keep every N-th colour/depth pair."),
    max_dt_ms: float = typer.Option(20.0, "--max-dt-ms", min=0.0, help="Largest colour/depth stamp difference."),
) -> None:
    """Colour + depth + CameraInfo of a ROS bag -> one frame folder per colour/depth pair, in time order."""
    from cellsight.io.rosbag import open_rgbd_bag

    check_outputs({}, [bag], {"output folder": out})
    imp = open_rgbd_bag(bag, rgb_topic, depth_topic, info_topic, every, max_dt_ms)
    clash = next((out / _frame_name(n) for n in range(len(imp)) if (out / _frame_name(n)).exists()), None)
    if clash is not None:
        raise UsageError(f"{clash}: exists already; import into a new or empty folder")
    created = not out.exists()
    output_dir(out, inputs=[bag])
    with output_errors(out):
        _write_all(imp, out, created)
    s, t = imp.skipped, imp.topics
    by_every = f", {s['every']} pair(s) by --every {every}" if every > 1 else ""
    say(f"wrote {len(imp)} frame(s) to {out} from colour {t.rgb}, depth {t.depth}, camera info {t.info}; skipped "
        f"{s['rgb']} colour and {s['depth']} depth message(s) without a partner within {max_dt_ms:g} ms{by_every}")
