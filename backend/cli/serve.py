"""``csr serve``: the backend service (FastAPI on uvicorn) with the control loop and the 3D scene."""

from __future__ import annotations

import argparse


NAME = "serve"
HELP = "run the operator console: the control loop, the HTTP API and the 3D scene"


def configure(parser: argparse.ArgumentParser):
    parser.add_argument("--config", metavar="FILE", help="TOML settings file (else $CSR_CONFIG)")
    parser.add_argument("--host", help="address to bind (default 127.0.0.1; others need a configured token)")
    parser.add_argument("--port", type=int, help="HTTP port (default 8000)")
    parser.add_argument("--driver", help="sim (default), can, or package.module:factory")
    parser.add_argument("--emulate", dest="can_emulate", action="store_const", const=True,
                        help="with --driver can: emulate the CAN devices on a virtual bus, backed by the simulator")
    parser.add_argument("--can-config", dest="can_config", metavar="FILE", help="CAN driver configuration (TOML)")
    parser.add_argument("--rate", dest="loop_rate_hz", type=float, help="control loop rate, Hz (default 500)")
    parser.add_argument("--preset", dest="sim_preset", help="simulator preset (prototype, ideal)")
    parser.add_argument("--seed", dest="sim_seed", type=int, help="simulator seed")
    parser.add_argument("--robot-params", dest="robot_params", metavar="FILE",
                        help="the controller's robot model (RobotParams TOML, e.g. a calibration's); default nominal")
    parser.add_argument("--data-dir", dest="data_dir", help="jobs database, recordings and token (default var/)")
    parser.add_argument("--viser-port", dest="viser_port", type=int,
                        help="loopback port of the viser server behind /scene/ (default: any free one)")
    parser.add_argument("--no-viser", dest="viser", action="store_const", const=False, help="no 3D scene server")
    parser.add_argument("--scene-software-fps", dest="scene_software_fps", type=float, metavar="FPS",
                        help="most frames/s the 3D view draws in a browser without a GPU while the robot "
                             "moves it (default 6; 0: no cap)")
    parser.add_argument("--scene-software-interactive-fps", dest="scene_software_interactive_fps", type=float,
                        metavar="FPS", help="the same while the camera is being moved (default 24; 0: no cap)")
    parser.add_argument("--foxglove-port", dest="foxglove_port", type=int, help="Foxglove WebSocket port (8765)")
    parser.add_argument("--no-foxglove", dest="no_foxglove", action="store_true", help="no Foxglove server")
    parser.add_argument("--log-level", default="warning", choices=["critical", "error", "warning", "info", "debug"])
    parser.add_argument("--print-config", action="store_true", help="print every setting with its description")

    def run(args: argparse.Namespace) -> int:
        import uvicorn
        from pydantic import ValidationError

        from backend.app import create_app
        from backend.config import Settings, describe_settings

        if args.print_config:
            print(describe_settings())
            return 0
        overrides = {k: getattr(args, k) for k in ("host", "port", "driver", "sim_preset", "sim_seed", "data_dir",
                                                     "viser_port", "viser", "foxglove_port", "can_emulate",
                                                     "can_config", "loop_rate_hz", "robot_params", "scene_software_fps",
                                                     "scene_software_interactive_fps")
                     if getattr(args, k) is not None}
        if args.config:
            overrides["config_file"] = args.config
        try:
            settings = Settings(**overrides)
            if args.no_foxglove:
                settings = settings.model_copy(update={"foxglove_port": None})
        except ValidationError as exc:
            raise ValueError(f"invalid settings:\n{exc}") from None
        settings.check_safe_to_serve()
        web_priority = web_side_priority(settings.web_nice)

        def started(runtime) -> None:
            runtime.web_priority = web_priority
            if web_priority["refused"]:
                runtime.warnings.append(f"web side: {web_priority['refused']}")

        app = create_app(settings, on_started=started, on_stopped=lambda rt: print(
            "csr serve: stopped cleanly (drives disabled, recordings closed, threads joined)", flush=True))
        config = uvicorn.Config(app, host=settings.host, port=settings.port, log_level=args.log_level,
                                lifespan="on", timeout_graceful_shutdown=5, ws_max_size=1 << 20,
                                ws_per_message_deflate=settings.ws_compression)
        class Server(uvicorn.Server):
            async def startup(self, sockets=None):
                await super().startup(sockets)
                if not self.should_exit:      # the port is bound: say where the console is
                    banner(app.state.runtime)

        server = Server(config)
        server.run()
        return 0 if server.started else 1

    return run


def web_side_priority(nice: int | None) -> dict:
    """This process (the web side; the processes it starts inherit it, the loop's is real time,
    the jobs' computing ones go to ``job_nice``) at nice value ``nice`` (None: as started);
    ``{"nice": the value now, "refused": why not, or None}``."""
    import os

    from drivers.realtime import set_nice

    refused = None if nice is None else set_nice(nice)
    return {"nice": os.getpriority(os.PRIO_PROCESS, 0), "refused": refused}


def banner(runtime) -> None:
    s = runtime.settings
    host = "127.0.0.1" if s.host in ("0.0.0.0", "::") else s.host
    lines = [f"CSR console: http://{host}:{s.port}/",
             f"  API docs:  http://{host}:{s.port}/docs",
             f"  driver:    {s.driver}" + (f" (preset {s.sim_preset}, seed {s.sim_seed})" if s.driver == "sim" else ""),
             f"  model:     {runtime.params.describe()}" + (f" ({s.robot_params})" if s.robot_params else ""),
             f"  data:      {s.data_dir}"]
    if runtime.scene is None:
        lines.append("  3D scene:  off")
    if runtime.foxglove is not None:
        lines.append(f"  Foxglove:  ws://{host}:{s.port}/foxglove")
    if runtime.token_generated:
        lines.append(f"  operator token (shown once, stored in {s.token_path}): {runtime.token}")
    else:
        lines.append(f"  operator token: {'configured' if s.token else f'in {s.token_path}'}")
    for warning in runtime.warnings:
        lines.append(f"  warning: {warning}")
    lines.append("Ctrl-C stops it (motors disabled, recordings closed).")
    print("\n".join(lines), flush=True)
