"""The page of ``torchpt view``: a viser GUI panel over the progressive image.

The image fills viser's 3D canvas (its background image), so viser's own mouse camera
(orbit: left drag, pan: right drag, zoom: wheel) steers the render: every camera
message becomes a :class:`~torchpt.view.state.CameraPose` for the render thread. The
render's width follows the window's aspect ratio, as the background image is
stretched to the canvas. Each control's callback only records a change with the
:class:`~torchpt.view.loop.ViewerLoop`; nothing here renders or waits on a render.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
from pathlib import Path

import numpy as np

from torchpt.config import INTEGRATORS, RenderSettings
from torchpt.denoise import DenoiseSettings
from torchpt.denoise.params import FEATURES
from torchpt.errors import TorchptError
from torchpt.tonemap import TONEMAP_MODES, linear_to_srgb, srgb_to_linear
from torchpt.view.display import VIEWS, DisplaySettings, Frame
from torchpt.view.loop import ViewerLoop, one_line
from torchpt.view.state import Accumulator, CameraPose

__all__ = ["ViewerPage"]

PHIS = (("phi_color", "φ_c colour"), ("phi_normal", "φ_n normal"), ("phi_position", "φ_x position"),
        ("sigma_luminance", "σ_l variance"))
MAX_LEVELS_SLIDER = 10


def _say(text: str) -> None:
    print(f"torchpt: {text}", file=sys.stderr, flush=True)


def _one_phi(value) -> float:
    """A φ as one number: a per-level list's geometric mean."""
    if isinstance(value, tuple):
        return float(math.exp(sum(math.log(v) for v in value) / len(value)))
    return float(value)


def _to_picker(rgb) -> tuple[int, int, int]:
    """Linear RGB in [0, 1] -> the sRGB 0..255 a colour picker shows."""
    srgb = linear_to_srgb(np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0))
    return tuple(int(round(float(c) * 255)) for c in srgb)


def _from_picker(value) -> tuple[float, float, float]:
    return tuple(float(c) for c in srgb_to_linear(np.asarray(value, dtype=np.float64) / 255.0))


class ViewerPage:
    """Builds the GUI on ``server`` and runs a :class:`ViewerLoop` for the scene loaded
    by :meth:`load_scene` (or shows why it could not be loaded)."""

    def __init__(self, server, *, device=None, settings: RenderSettings | None = None, height: int | None = None,
                 spp_target: int | None = None, denoise: DenoiseSettings | None = None, out_dir: str = "out",
                 max_fps: float = 30.0) -> None:
        self.server = server
        self.device = device
        self.settings = settings or RenderSettings()
        self.height = height
        self.max_fps = max_fps
        self.ds = (denoise or DenoiseSettings()).resolved()
        self.loop: ViewerLoop | None = None
        self.acc: Accumulator | None = None
        self.aspect: float | None = None
        self._syncing = False
        self._lock = threading.Lock()
        self._watched: set[int] = set()  # clients whose camera steers the render
        self._build(spp_target, out_dir)

    # ---- the panel ----------------------------------------------------------------------------
    def _build(self, spp_target, out_dir) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False)
        self.status = gui.add_markdown("loading…")
        self.frame_info = gui.add_markdown("")
        self.message = gui.add_markdown("")
        with gui.add_folder("Render"):
            self.pause = gui.add_button("Pause", hint="pause or resume adding samples")
            self.spp_target = gui.add_number("spp target (0: none)", initial_value=int(spp_target or 0), min=0,
                                             step=1)
            self.integrator = gui.add_dropdown("integrator", INTEGRATORS, initial_value=self.settings.integrator)
            self.height_input = gui.add_number("height (px)", initial_value=int(self.height or 0), min=0,
                                               max=2160, step=1, hint="0: the scene's; the width follows the window")
            self.exposure = gui.add_slider("exposure (stops)", min=-8.0, max=8.0, step=0.1, initial_value=0.0)
            self.tonemap = gui.add_dropdown("tone map", TONEMAP_MODES, initial_value="clamp")
            self.restart = gui.add_button("Restart", hint="drop the samples and start again")
            self.out_dir = gui.add_text("save to folder", initial_value=out_dir)
            self.out_name = gui.add_text("file name", initial_value="")
            self.save_image = gui.add_button("Save EXR/PNG", hint="as torchpt render writes them (atomically)")
        with gui.add_folder("View"):
            self.view = gui.add_dropdown("view", VIEWS, initial_value="beauty")
        with gui.add_folder("Denoiser"):
            self.denoise_on = gui.add_checkbox("denoiser on", initial_value=True)
            self.features = gui.add_dropdown("features", FEATURES, initial_value=self.ds.features,
                                             hint="normalized: scale-free distances; raw: the original formula")
            self.levels = gui.add_slider("levels", min=0, max=MAX_LEVELS_SLIDER, step=1,
                                         initial_value=min(self.ds.levels, MAX_LEVELS_SLIDER))
            self.phi_sliders = {name: gui.add_slider(f"{label} (log10)", min=-5.0, max=5.0, step=0.01,
                                                     initial_value=round(math.log10(_one_phi(getattr(self.ds, name))), 2))
                                for name, label in PHIS}
            self.decay = gui.add_slider("colour decay", min=0.05, max=2.0, step=0.05,
                                        initial_value=float(self.ds.color_decay))
            self.demodulate = gui.add_checkbox("albedo demodulation", initial_value=self.ds.demodulate_albedo)
            self.variance = gui.add_checkbox("variance guidance", initial_value=self.ds.use_variance)
            self.denoise_info = gui.add_markdown("")
            self.learned_path = gui.add_text("learned φ's (denoise.yaml)", initial_value="")
            self.load_learned = gui.add_button("Load learned φ's")
            self.save_path = gui.add_text("save settings to", initial_value=str(Path(out_dir) / "denoise.yaml"))
            self.save_settings = gui.add_button("Save these settings",
                                                hint="a denoise.yaml that torchpt render --config accepts")
        with gui.add_folder("Scene"):
            self.scene_path = gui.add_text("scene", initial_value="")
            self.load_button = gui.add_button("Load scene")
            self.material = gui.add_dropdown("material", ("-",), initial_value="-")
            self.base_color = gui.add_rgb("base colour", initial_value=(255, 255, 255))
            self.emission_color = gui.add_rgb("emission colour", initial_value=(0, 0, 0))
            self.emission_strength = gui.add_number("emission strength", initial_value=0.0, min=0.0, step=0.1)
        self._wire()
        self._show_denoise_info()

    def _wire(self) -> None:
        self.pause.on_click(lambda _: self._toggle_pause())
        self.restart.on_click(lambda _: self.loop and self.loop.restart())
        self.spp_target.on_update(lambda _: self.loop and self.loop.set_spp_target(int(self.spp_target.value or 0)))
        self.integrator.on_update(lambda _: self.loop and self.loop.set_integrator(self.integrator.value))
        self.height_input.on_update(lambda _: self._resize())
        for handle, key in ((self.exposure, "exposure"), (self.tonemap, "tonemap"), (self.view, "view"),
                            (self.denoise_on, "denoise")):
            handle.on_update(lambda _, h=handle, k=key: self.loop and self._display(**{k: h.value}))
        self.levels.on_update(lambda _: self._denoise_changed("levels"))
        self.features.on_update(lambda _: self._denoise_changed("features"))
        for name, handle in self.phi_sliders.items():
            handle.on_update(lambda _, n=name: self._denoise_changed(n))
        for name, handle in (("color_decay", self.decay), ("demodulate_albedo", self.demodulate),
                             ("use_variance", self.variance)):
            handle.on_update(lambda _, n=name: self._denoise_changed(n))
        self.load_learned.on_click(lambda _: self.load_learned_settings())
        self.save_settings.on_click(lambda _: self.save_settings_file())
        self.save_image.on_click(lambda _: self.save_image_files())
        self.load_button.on_click(lambda _: self.load_scene(self.scene_path.value))
        self.material.on_update(lambda _: self._show_material())
        self.base_color.on_update(lambda _: self._material_changed(base_color=True))
        self.emission_color.on_update(lambda _: self._material_changed(emission=True))
        self.emission_strength.on_update(lambda _: self._material_changed(emission=True))
        self.server.on_client_connect(self._client_connected)

    # ---- messages -----------------------------------------------------------------------------
    def error(self, text: str) -> None:
        """Show ``text`` on the page and print it as one line in the terminal."""
        self.message.content = f"<span style='color:#c00'>⚠ {text}</span>"
        _say(f"error: {text}")

    def note(self, text: str) -> None:
        self.message.content = text
        _say(text)

    # ---- the scene ----------------------------------------------------------------------------
    def load_scene(self, scene_arg) -> bool:
        """Load ``scene_arg`` (a built-in name or a file) and start rendering it; on a
        :class:`~torchpt.errors.TorchptError` the page shows it and the old render goes on."""
        from torchpt.io.loaders import load_scene

        text = str(scene_arg or "cornell").strip() or "cornell"
        self.message.content = f"loading {text} …"
        try:
            scene = load_scene(text)
            acc = Accumulator(scene, self.settings, self.device)
        except (TorchptError, FileNotFoundError) as e:
            self.status.content = "**no render**" if self.loop is None else self.status.content
            self.error(one_line(e))
            return False
        with self._lock:
            if self.loop is not None:
                self.loop.stop()
            self.acc = acc
            self.scene_path.value = text
            if not self.out_name.value:
                self.out_name.value = Path(str(scene.name)).name or "render"
            self._set_initial_camera(acc.pose)
            self._resize(start=False)
            self.loop = ViewerLoop(acc, self._show, display=self._display_settings(), denoise=self.ds,
                                   spp_target=int(self.spp_target.value or 0) or None, max_fps=self.max_fps,
                                   on_error=self.error).start()
        self.message.content = ""
        self._syncing = True
        try:
            mat = acc.materials
            names = tuple(f"{i}: {mat.names[i] if i < len(mat.names) else f'material {i}'}"
                          for i in range(len(mat))) or ("-",)
            self.material.options = names
            self.material.value = names[0]
        finally:
            self._syncing = False
        self._show_material()
        for client in self.server.get_clients().values():
            self._client_connected(client)
        _say(f"viewing {scene.name} ({scene.source or 'built-in'}) on {acc.device}")
        return True

    def _set_initial_camera(self, pose: CameraPose) -> None:
        up = np.asarray(pose.up, dtype=np.float64)
        self.server.scene.set_up_direction(tuple(up / np.linalg.norm(up)))
        cam = self.server.initial_camera
        cam.position, cam.look_at, cam.up = pose.eye, pose.lookat, pose.up
        cam.fov = math.radians(pose.fov_y)

    def _client_connected(self, client) -> None:
        acc = self.acc
        if acc is None:
            return
        pose = acc.pose
        with client.atomic():
            client.camera.up_direction = pose.up
            client.camera.position = pose.eye
            client.camera.look_at = pose.lookat
            client.camera.fov = math.radians(pose.fov_y)
        if client.client_id not in self._watched:
            self._watched.add(client.client_id)
            client.camera.on_update(self._camera_moved)

    def _camera_moved(self, camera) -> None:
        if self.loop is None:
            return
        self.loop.set_camera(CameraPose(tuple(camera.position), tuple(camera.look_at), tuple(camera.up_direction),
                                        math.degrees(camera.fov)))
        if camera.aspect and (self.aspect is None or abs(camera.aspect - self.aspect) > 1e-3):
            self.aspect = float(camera.aspect)
            self._resize()

    def _resize(self, start: bool = True) -> None:
        """Render height: the control's (0: the ``--height`` option, else the scene's);
        the width follows the window's aspect once a browser has reported it (the
        scene's until then)."""
        acc = self.acc
        if acc is None:
            return
        sw, sh = acc.scene_size
        h = int(self.height_input.value or 0) or self.height or sh
        w = max(1, round(h * (self.aspect or sw / sh)))
        if start and self.loop is not None:
            self.loop.set_resolution(w, h)
            return
        try:
            acc.set_resolution(w, h)
        except TorchptError as e:
            self.error(one_line(e))

    # ---- materials ----------------------------------------------------------------------------
    def _material_index(self) -> int | None:
        text = str(self.material.value)
        return int(text.split(":", 1)[0]) if ":" in text else None

    def _show_material(self) -> None:
        i = self._material_index()
        if i is None or self.acc is None or self._syncing:
            return
        mat = self.acc.materials
        base = mat.base_color[i].detach().cpu().double().numpy()
        em = mat.emission[i].detach().cpu().double().numpy()
        strength = float(em.max())
        self._syncing = True
        try:
            self.base_color.value = _to_picker(base)
            self.emission_color.value = _to_picker(em / strength if strength > 0 else em)
            self.emission_strength.value = round(strength, 4)
        finally:
            self._syncing = False

    def _material_changed(self, base_color: bool = False, emission: bool = False) -> None:
        i = self._material_index()
        if self._syncing or i is None or self.loop is None:
            return
        if base_color:
            self.loop.set_material(i, base_color=_from_picker(self.base_color.value))
        if emission:
            strength = float(self.emission_strength.value)
            self.loop.set_material(i, emission=tuple(c * strength for c in _from_picker(self.emission_color.value)))

    # ---- render and display controls ----------------------------------------------------------
    def _toggle_pause(self) -> None:
        if self.loop is None:
            return
        self.loop.set_paused(not self.loop.paused)
        self.pause.label = "Resume" if self.loop.paused else "Pause"

    def _display_settings(self) -> DisplaySettings:
        return DisplaySettings(view=self.view.value, exposure=float(self.exposure.value), tonemap=self.tonemap.value,
                               denoise=bool(self.denoise_on.value))

    def _display(self, **changes) -> None:
        try:
            self.loop.set_display(**changes)
        except TorchptError as e:
            self.error(one_line(e))

    # ---- denoiser -----------------------------------------------------------------------------
    def _denoise_changed(self, name: str) -> None:
        if self._syncing:
            return
        ds = self.ds
        try:
            if name == "levels":
                L = int(self.levels.value)
                # Per-level lists of another length cannot follow: each becomes its mean.
                per_level = {k: _one_phi(getattr(ds, k)) for k, _ in PHIS if isinstance(getattr(ds, k), tuple)}
                ds = dataclasses.replace(ds, levels=L, filter_size=None, **per_level)
            elif name == "features":
                # Each form has its own φ scale: switching takes that form's defaults.
                ds = dataclasses.replace(ds, features=str(self.features.value),
                                         **{k: None for k, _ in PHIS}).resolved()
            elif name in self.phi_sliders:
                ds = dataclasses.replace(ds, **{name: float(10.0 ** self.phi_sliders[name].value)})
            elif name == "color_decay":
                ds = dataclasses.replace(ds, color_decay=float(self.decay.value))
            else:
                handle = self.demodulate if name == "demodulate_albedo" else self.variance
                ds = dataclasses.replace(ds, **{name: bool(handle.value)})
        except TorchptError as e:
            self.error(one_line(e))
            return
        self._use_denoise(ds)

    def _use_denoise(self, ds: DenoiseSettings) -> None:
        ds = ds.resolved()
        self.ds = ds
        if self.loop is not None:
            self.loop.set_denoise(ds)
        self._show_denoise_info()

    def _show_denoise_info(self) -> None:
        from torchpt.denoise import filter_size_for_levels

        def fmt(v):
            return "per level " + ", ".join(f"{x:.3g}" for x in v) if isinstance(v, tuple) else f"{v:.4g}"

        ds = self.ds
        self.denoise_info.content = (f"filter size {filter_size_for_levels(ds.levels)} px · "
                                     + " · ".join(f"{label.split()[0]} {fmt(getattr(ds, k))}" for k, label in PHIS))

    def _sync_denoise_controls(self) -> None:
        ds = self.ds
        self._syncing = True
        try:
            self.levels.value = min(ds.levels, MAX_LEVELS_SLIDER)
            self.features.value = ds.features
            for name, handle in self.phi_sliders.items():
                handle.value = float(np.clip(round(math.log10(_one_phi(getattr(ds, name))), 2), -5.0, 5.0))
            self.decay.value = float(np.clip(ds.color_decay, 0.05, 2.0))
            self.demodulate.value = ds.demodulate_albedo
            self.variance.value = ds.use_variance
        finally:
            self._syncing = False

    def load_learned_settings(self) -> None:
        """Load learned φ's: the denoise.yaml named in its text field."""
        from torchpt.view.denoise_yaml import load_denoise_yaml

        try:
            ds = load_denoise_yaml(self.learned_path.value.strip())
        except TorchptError as e:
            self.error(one_line(e))
            return
        self._use_denoise(ds)
        self._sync_denoise_controls()
        self.note(f"loaded the denoiser settings of {self.learned_path.value.strip()}")

    def save_settings_file(self) -> None:
        """Save these settings: a denoise.yaml at the path in its text field."""
        from torchpt.view.denoise_yaml import save_denoise_yaml

        try:
            path = save_denoise_yaml(self.save_path.value.strip(), self.ds)
        except TorchptError as e:
            self.error(one_line(e))
            return
        self.note(f"wrote {path} (torchpt render --config {path} renders with these settings)")

    def save_image_files(self) -> list[Path]:
        """Save EXR/PNG: the current samples as ``torchpt render`` writes them; returns the paths."""
        from torchpt.api import denoise_result, save

        latest = self.loop.latest if self.loop is not None else None
        if latest is None:
            self.error("nothing to save yet: no batch has finished")
            return []
        result, display = latest[0], self.loop.display
        try:
            out, name = self.out_dir.value.strip() or "out", self.out_name.value.strip() or "render"
            written = save(result, out, name, tonemap=display.tonemap, exposure=display.exposure)
            if display.denoise:
                written += denoise_result(result, out, name, self.ds.to_dict(), tonemap=display.tonemap,
                                          exposure=display.exposure)
        except TorchptError as e:
            self.error(one_line(e))
            return []
        self.note(f"wrote {len(written)} files at {result.spp} spp: {', '.join(str(p) for p in written[:2])}, …")
        return written

    # ---- frames -------------------------------------------------------------------------------
    def _show(self, frame: Frame, stats: dict) -> None:
        """The sink of the loop's presenter thread: one background image and the status."""
        self.server.scene.set_background_image(frame.image, format="jpeg", jpeg_quality=92)
        target = stats["spp_target"] or "∞"
        state = ("stopped" if stats["error"] else "paused" if stats["paused"] else "done" if stats["done"]
                 else "rendering")
        rate = stats["samples_per_second"]
        rate = f"{rate / 1e6:.2f} M" if rate >= 1e6 else f"{rate / 1e3:.1f} k"
        self.status.content = (f"**spp {stats['spp']}** / {target} · {rate}samples/s · {stats['seconds']:.1f} s · "
                               f"{stats['fps']:.0f} fps · "
                               f"{stats['width']}×{stats['height']} · {stats['integrator']} · {state}")
        self.frame_info.content = (f"<small>view {frame.view} · mean {frame.mean:.6f} · non-finite "
                                   f"{frame.nonfinite} · frame {stats['frames']} · dropped {stats['dropped']}"
                                   f"{f' · denoise {frame.denoise_seconds * 1e3:.0f} ms' if frame.denoise_seconds else ''}"
                                   "</small>")

    def close(self) -> None:
        if self.loop is not None:
            self.loop.stop()
