"""``cellsight calibrate ...``: camera-to-robot calibration."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import check_outputs, say, write_json, write_png, write_text

app = typer.Typer(help="Camera-to-robot calibration.", no_args_is_help=True)


@app.command("points")
def points(
    pairs: Path = typer.Argument(..., help="PAIRS.csv: camera_x,camera_y,camera_z,robot_x,robot_y,robot_z (m)."),
    out: Path = typer.Option(..., "--out", help="T.json to write (a residual report PNG is written beside it)."),
    method: str = typer.Option("kabsch", "--method", help="kabsch | umeyama | pinv (the paper's baseline)"),
    ransac: bool = typer.Option(False, "--ransac", help="Reject outlier pairs first (RANSAC)."),
    threshold_mm: float = typer.Option(3.0, "--threshold-mm", min=0.01, max=1000.0, help="RANSAC inlier distance."),
) -> None:
    """Fit T_robot_camera to point pairs; report residuals and leave-one-out error."""
    from cellsight.calib.points import calibrate_points, read_pairs_csv
    from cellsight.calib.report import residual_plot
    from cellsight.core.errors import InputError

    png = out.with_suffix(".png")
    check_outputs({"result JSON": out, "residual plot": png}, [pairs])
    cam, rob = read_pairs_csv(pairs)
    try:
        fit = calibrate_points(cam, rob, method, ransac, threshold_mm)
    except InputError as e:  # the library speaks of arrays; name the file they came from
        raise type(e)(f"{pairs}: {e}") from None
    data = fit.to_json()
    write_json(data, out)
    write_png(png, residual_plot(fit.residuals_mm, f"{method}{' + RANSAC' if ransac else ''}", fit.inliers))
    loo = data.get("leave_one_out_mm", {})
    say(f"{method}{' + RANSAC' if ransac else ''}: {data['n_pairs']} pairs ({sum(data['inliers'])} inliers), "
        f"residual mean {data['mean_mm']:.3f} mm, max {data['max_mm']:.3f} mm"
        + (f"; leave-one-out mean {loo['mean']:.3f} mm, max {loo['max']:.3f} mm" if loo else ""))
    if method == "pinv":
        err = fit.rotation_orthogonality_error
        say(f"  note: pinv does not constrain the rotation (orthogonality error {err:.2e})")
    say(f"  wrote {out} and {png}")


@app.command("handeye")
def handeye(
    frames: Path = typer.Argument(..., help="Folder of frame folders (sorted by name), one per robot pose."),
    poses: Path = typer.Option(..., "--poses", help="Robot poses T_base_gripper: JSON (4x4 or xyz+quat_xyzw) or CSV."),
    board: Path = typer.Option(..., "--board", help="ChArUco board.yaml."),
    out: Path = typer.Option(..., "--out", help="T.json to write (plus an easy_handeye YAML beside it)."),
    mode: str = typer.Option("eye_in_hand", "--mode", help="eye_in_hand | eye_to_hand"),
    method: str = typer.Option("all", "--method", help="all | tsai | park | horaud | andreff | daniilidis | shah | li"),
) -> None:
    """AX = XB hand-eye calibration from robot poses and ChArUco detections."""
    import numpy as np

    from cellsight.calib.board import CharucoSpec, detect_board_pose
    from cellsight.calib.handeye import calibrate_handeye, load_poses, view_residuals_mm
    from cellsight.calib.report import residual_plot
    from cellsight.core.errors import InputError, NoDataError
    from cellsight.core.frame import load_frame

    png, yaml_path = out.with_suffix(".png"), out.with_name(out.stem + "_easy_handeye.yaml")
    check_outputs({"result JSON": out, "residual plot": png, "easy_handeye YAML": yaml_path}, [poses, board, frames])
    spec = CharucoSpec.from_yaml(board)
    robot = load_poses(poses)
    if not frames.is_dir():
        raise InputError(f"{frames}: no such folder of frames")
    dirs = sorted(d for d in frames.iterdir() if (d / "camera.json").is_file())
    if len(dirs) != len(robot):
        raise InputError(f"{len(dirs)} frame folders in {frames} but {len(robot)} robot poses in {poses}")
    A, B, skipped = [], [], []
    for d, T in zip(dirs, robot):
        f = load_frame(d, check_depth=False)
        if f.rgb is None:
            raise InputError(f"{d}: hand-eye calibration needs rgb.png")
        try:
            B.append(detect_board_pose(f.rgb, f.intrinsics, spec)[0])
            A.append(T)
        except NoDataError:
            skipped.append(d.name)
    res = calibrate_handeye(A, B, mode, method, names=(f"robot poses of {poses}", f"board poses seen in {frames}"))
    data = res.to_json()
    data["poses_used"], data["poses_skipped"] = len(A), skipped
    per_view = view_residuals_mm(mode, res.T, A, B)
    data["view_residuals_mm"] = np.round(per_view, 4).tolist()
    write_json(data, out)
    write_png(png, residual_plot(per_view, f"{mode} {res.method}: board-pose spread"))
    write_text(yaml_path, res.easy_handeye_yaml())
    say(f"{mode}: {len(A)} poses used" + (f", board not found in {', '.join(skipped)}" if skipped else ""))
    for name, r in res.methods.items():
        mark = "*" if name == res.method else " "
        if r.T is None:
            say(f" {mark} {name:11s} {r.status}")
        else:
            say(f" {mark} {name:11s} residual {r.rot_deg:.3f} deg, {r.trans_mm:.2f} mm  ({r.status})")
    say(f"  best: {res.method}; wrote {out} and {yaml_path}")
