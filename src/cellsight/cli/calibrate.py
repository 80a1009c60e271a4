"""``cellsight calibrate ...``: camera-to-robot calibration."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import say, write_json

app = typer.Typer(help="Camera-to-robot calibration.", no_args_is_help=True)


@app.command("points")
def points(
    pairs: Path = typer.Argument(..., help="PAIRS.csv: camera_x,camera_y,camera_z,robot_x,robot_y,robot_z (m)."),
    out: Path = typer.Option(..., "--out", help="T.json to write (a residual report PNG is written beside it)."),
    method: str = typer.Option("kabsch", "--method", help="kabsch | umeyama | pinv (the paper's baseline)"),
    ransac: bool = typer.Option(False, "--ransac", help="Reject outlier pairs first (RANSAC)."),
    threshold_mm: float = typer.Option(3.0, "--threshold-mm", min=0.01, help="RANSAC inlier distance."),
) -> None:
    """Fit T_robot_camera to point pairs; report residuals and leave-one-out error."""
    import cv2

    from cellsight.calib.points import calibrate_points, read_pairs_csv
    from cellsight.calib.report import residual_plot

    cam, rob = read_pairs_csv(pairs)
    fit = calibrate_points(cam, rob, method, ransac, threshold_mm)
    data = fit.to_json()
    write_json(data, out)
    png = out.with_suffix(".png")
    cv2.imwrite(str(png), residual_plot(fit.residuals_mm, f"{method}{' + RANSAC' if ransac else ''}", fit.inliers))
    loo = data.get("leave_one_out_mm", {})
    say(f"{method}{' + RANSAC' if ransac else ''}: {data['n_pairs']} pairs ({sum(data['inliers'])} inliers), "
        f"residual mean {data['mean_mm']:.3f} mm, max {data['max_mm']:.3f} mm"
        + (f"; leave-one-out mean {loo['mean']:.3f} mm, max {loo['max']:.3f} mm" if loo else ""))
    if method == "pinv":
        err = fit.rotation_orthogonality_error
        say(f"  note: pinv does not constrain the rotation (orthogonality error {err:.2e})")
    say(f"  wrote {out} and {png}")
