"""``cellsight serve``: the vision server (HTTP API + operator page, optional robot socket)."""

from __future__ import annotations

from pathlib import Path

import typer

from cellsight.cli.common import say
from cellsight.core.errors import UsageError

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)


def serve(
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address; a non-local one requires --token."),
    port: int = typer.Option(8750, "--port", min=0, max=65535, help="HTTP port (0: any free port)."),
    data: Path = typer.Option(Path("cellsight_data"), "--data", help="Results store (SQLite index + files)."),
    camera: str = typer.Option("sim", "--camera", help="sim | realsense | folder:DIR (for {\"capture\": true})."),
    arm: str = typer.Option("sim", "--arm", help="sim | xarm (the active tube-rack scan)."),
    cell: Path | None = typer.Option(None, "--cell", help="cell.yaml (devices, hand-eye; see docs/hardware.md)."),
    library: Path | None = typer.Option(None, "--library", help="Type library (default: DATA/types.sqlite)."),
    rack: Path | None = typer.Option(None, "--rack", help="rack.yaml for requests without one (default: 5x10)."),
    product: str | None = typer.Option(None, "--product", help="product.yaml or a shipped product for plans."),
    handeye: Path | None = typer.Option(None, "--handeye", help="T.json (T_robot_camera) for depalletize plans."),
    token: str | None = typer.Option(None, "--token", envvar="CELLSIGHT_TOKEN",
                                     help="Bearer token required on every request but /healthz."),
    max_upload_mb: float = typer.Option(64.0, "--max-upload-mb", min=0.01, help="Largest accepted upload."),
    robot_port: int | None = typer.Option(None, "--robot-port", min=0, max=65535,
                                          help="Also serve the robot socket (newline JSON over TCP), e.g. 5001."),
    seed: int = typer.Option(0, "--seed", min=0, help="Seed of the simulated camera / cell."),
) -> None:
    """Run the vision server: HTTP API (OpenAPI at /docs), operator page at /, optional robot socket."""
    try:
        import uvicorn

        from cellsight.service.app import create_app
    except ImportError as e:
        raise UsageError(f"the server needs the service extra: pip install 'cellsight[service]' ({e.name})") from None
    from cellsight.service.robot import RobotServer
    from cellsight.service.vision import ServiceConfig, VisionService

    if host not in LOCAL_HOSTS and not token:
        raise UsageError(f"--host {host} is not local: pass --token TOKEN (or set CELLSIGHT_TOKEN)")
    cfg = ServiceConfig(data=data, camera=camera, arm=arm, cell=cell, library=library, rack=rack, product=product,
                        handeye=handeye, token=token, max_upload_mb=max_upload_mb, seed=seed)
    svc = VisionService(cfg)
    robot = None
    try:
        if robot_port is not None:
            try:
                robot = RobotServer(host, robot_port, svc).start()
            except OSError as e:
                raise UsageError(f"robot socket {host}:{robot_port}: {e.strerror}") from None
            say(f"robot socket on {host}:{robot.port} (newline-delimited JSON)")
        say(f"cellsight vision server on http://{host}:{port}/ (API docs at /docs); results in {data}")
        uvicorn.run(create_app(cfg, svc), host=host, port=port, log_level="warning")
    finally:
        if robot is not None:
            robot.stop()


def register_bench(bench_app: typer.Typer) -> None:
    @bench_app.command("service")
    def bench_service(
        out: Path = typer.Option(Path("bench_out/service"), "--out", help="Folder for summary.json."),
        seed: int = typer.Option(0, "--seed", min=0, help="Seed of the simulated rack frame."),
        requests: int = typer.Option(200, "--requests", min=1, help="Sequential requests of the memory check."),
        runs: int = typer.Option(15, "--runs", min=1, help="Timed requests (median)."),
        kills: int = typer.Option(1, "--kills", min=1, help="kill -9 points (each: restart and check)."),
    ) -> None:
        """The vision server: request latency vs in-process, 20 concurrent clients, memory, kill -9 durability."""
        from cellsight.bench.service import run

        s = run(out, seed, requests, runs, kills)
        m, k = s["memory_mb"], s["kill9"]
        say(f"occupancy {s['frame']}: request {s['request_ms']:.0f} ms vs in-process {s['in_process_ms']:.0f} ms "
            f"(ratio {s['ratio']:.2f}, target <= 1.2); 20 concurrent: {s['concurrent_20']['answered']}/20 answered "
            f"in {s['concurrent_20']['wall_s']:.1f} s; memory +{m['growth']:.1f} MB over {requests} requests "
            f"(target <= 50); kill -9 x{k['kills']}: {k['lost']} of {k['answered_before_kill']} answered results lost, "
            f"library {k['library_integrity']}; wrote {out / 'summary.json'}")
