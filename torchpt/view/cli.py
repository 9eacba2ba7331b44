"""``torchpt view``: serve the progressive viewer page, print where it is, run until Ctrl-C.

``add_parser(subparsers)`` registers the subcommand and imports nothing heavy;
``run(args)`` starts it. User errors raise :class:`~torchpt.errors.TorchptError`
(the top-level CLI prints them as one line).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import socket
import sys
import time

from torchpt.cli import positive_int
from torchpt.errors import TorchptError

__all__ = ["add_parser", "run", "check_port"]


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 … 65535, got {value}")
    return value


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 512x512, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"resolution must be positive, got {text!r}")
    return w, h


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "view", help="interactive progressive viewer in the browser, with live denoiser controls",
        description="Render a scene progressively and show it on a local web page (viser): the image, its "
                    "G-buffer views, denoiser controls acting on the current samples, and a mouse camera. "
                    "Needs the view extra: pip install -e \".[view]\". See docs/viewer.md.")
    p.add_argument("scene", nargs="?", default=None,
                   help="built-in scene name or a .txt/.yaml scene file (default: cornell)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (default: auto = cuda if available)")
    p.add_argument("--port", type=_port, default=8080, help="port of the page (default 8080)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to listen on (default 127.0.0.1: this machine only; reach it over ssh -L)")
    p.add_argument("--height", type=positive_int,
                   help="render height in pixels (default: the scene's); the width follows the window")
    p.add_argument("--spp", type=positive_int, help="stop adding samples at this spp (default: never)")
    p.add_argument("--integrator", choices=("nee", "naive"), help="nee (default) or naive")
    p.add_argument("--denoise-settings", metavar="FILE",
                   help="start from the denoiser settings of a denoise.yaml (torchpt train-denoiser's)")
    p.add_argument("--out", default="out", help="folder the Save buttons write to (default: ./out)")
    p.add_argument("--max-fps", type=float, default=30.0, help="frames sent per second, at most (default 30)")
    p.add_argument("--benchmark-frames", type=positive_int, metavar="N",
                   help="no page: measure the frames per second of N frames per case (beauty, denoised, "
                        "orbit) headless, print a table and exit")
    p.add_argument("--resolution", type=_resolution, default=(512, 512), metavar="WxH",
                   help="the benchmark's image size (default 512x512)")
    p.add_argument("--benchmark-json", metavar="FILE", help="also write the benchmark's rows as JSON")
    return p


def check_port(host: str, port: int) -> None:
    """Raise :class:`TorchptError` when ``port`` on ``host`` cannot be listened on."""
    if port == 0:
        return
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # As the server will: a port held only by closed connections (TIME_WAIT) is free.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            why = "is in use" if e.errno in (98, 48, 10048) else f"cannot be used ({e.strerror})"
            raise TorchptError(f"port {port} on {host} {why}: pick another with --port N "
                               "(or stop what holds it, e.g. another torchpt view)") from None


@contextlib.contextmanager
def _quiet():
    """viser prints a banner of its own at start and a line at stop; the URL lines
    printed here replace them."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def start_server(host: str, port: int):
    """A viser server listening on ``host``:``port`` (0: any free port), or a
    :class:`TorchptError` saying that the port is taken."""
    viser = _viser()
    check_port(host, port)
    with _quiet():
        server = viser.ViserServer(host=host, port=port, label="torchpt view", verbose=False)
    if port and server.get_port() != port:  # taken between the check and the start
        stop_server(server)
        raise TorchptError(f"port {port} on {host} is in use: pick another with --port N")
    return server


def stop_server(server) -> None:
    with _quiet():
        server.stop()


def _viser():
    try:
        import viser
    except ImportError:
        raise TorchptError("torchpt view needs viser, the page's library: pip install -e \".[view]\" "
                           "(or pip install \"viser>=1.1\")") from None
    return viser


def _settings(args):
    from torchpt.config import RenderSettings

    s = RenderSettings()
    if args.integrator:
        s.integrator = args.integrator
    return s.validate()


def run(args: argparse.Namespace) -> int:
    from torchpt.api import resolve_device

    device = resolve_device(args.device)
    if not 0 < args.max_fps < float("inf"):
        raise TorchptError(f"--max-fps must be a positive number, got {args.max_fps:g}")
    denoise = None
    if args.denoise_settings:
        from torchpt.view.denoise_yaml import load_denoise_yaml

        denoise = load_denoise_yaml(args.denoise_settings)
    if args.benchmark_frames:
        return _benchmark(args, device)
    server = start_server(args.host, args.port)
    page = None
    try:
        from torchpt.view.ui import ViewerPage

        port = server.get_port()
        here = "localhost" if args.host in ("127.0.0.1", "localhost", "::1") else args.host
        print(f"torchpt: viewer at http://{here}:{port}", flush=True)
        print(f"torchpt: from another machine: ssh -L {port}:localhost:{port} {socket.gethostname()}  "
              f"then open http://localhost:{port}   (Ctrl-C stops)", flush=True)
        page = ViewerPage(server, device=device, settings=_settings(args), height=args.height,
                          spp_target=args.spp, denoise=denoise, out_dir=args.out, max_fps=args.max_fps)
        page.load_scene(args.scene)
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        if page is not None:
            page.close()
        stop_server(server)
    print("torchpt: viewer stopped", file=sys.stderr)
    return 0


def _benchmark(args, device) -> int:
    from torchpt.io.loaders import load_scene
    from torchpt.view.bench import benchmark, format_table, write_json

    scene = load_scene(args.scene or "cornell")
    send, server, folder, how = None, None, None, "viser image message (JPEG)"
    try:
        server = start_server("127.0.0.1", 0)
    except TorchptError:
        import tempfile

        from torchpt.io.images import write_image

        # Without viser the encode is measured through OpenImageIO: a JPEG file in memory-backed /dev/shm.
        folder = tempfile.mkdtemp(prefix="torchpt-view-bench.", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
        how = "viser not installed: JPEG written by OpenImageIO instead"

        def send(frame):
            write_image(os.path.join(folder, "frame.jpg"), frame.image.astype("float32") / 255.0)
    if server is not None:
        def send(frame):
            server.scene.set_background_image(frame.image, format="jpeg", jpeg_quality=92)
    try:
        rows = benchmark(scene, device=device, resolution=args.resolution, frames=args.benchmark_frames,
                         settings=_settings(args), send=send)
    finally:
        if server is not None:
            stop_server(server)
        if folder is not None:
            import shutil

            shutil.rmtree(folder, ignore_errors=True)
    print(format_table(rows, device))
    print(f"each frame to: {how}")
    if args.benchmark_json:
        write_json(args.benchmark_json, rows, device)
    return 0
