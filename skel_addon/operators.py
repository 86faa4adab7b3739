"""Skel's operators: thin adapters that call skel.pipeline and hand the result to scene.py.

Every operator is `_guarded`: whatever goes wrong inside it (a bad file, a missing wheel, a
bug) ends as one report line naming the file and what was expected, and whatever it had added
to the blend file is removed, so no operator shows a Python traceback or leaves half a result.
"""

from __future__ import annotations

import functools
import sys
import warnings
from pathlib import Path

import bpy
from bpy.props import CollectionProperty, EnumProperty, StringProperty
from bpy_extras.io_utils import ImportHelper

from .preferences import output_folder, preferences, sample_folder
from .properties import METHOD_ITEMS

# The modules the extension bundles as wheels (build.py ADDON_WHEELS), by import name.
_BUNDLED = {"ezc3d", "scipy", "skimage", "lazy_loader", "trimesh", "nibabel", "packaging",
            "typing_extensions", "pydicom"}


def _one_line(exc) -> str:
    return " ".join(str(exc).split())


# The kinds of data-block an operator may add; on failure the new ones are removed.
_KINDS = ("objects", "meshes", "collections", "actions", "materials", "node_groups", "cameras",
          "lights", "worlds", "images", "scenes")


def _datablocks() -> dict[str, set[int]]:
    # session_uid, not the memory address: an address freed by the user may be reused.
    return {kind: {block.session_uid for block in getattr(bpy.data, kind)} for kind in _KINDS}


def _remove_new(before: dict[str, set[int]] | None) -> None:
    if before is None:
        return
    new = [block for kind in _KINDS for block in getattr(bpy.data, kind)
           if block.session_uid not in before[kind]]
    if new:
        bpy.data.batch_remove(new)


def _platform() -> str:
    import platform

    machine = platform.machine().lower()
    arch = "arm64" if machine in ("arm64", "aarch64") else "x64"
    system = {"darwin": "macos", "win32": "windows"}.get(sys.platform, "linux")
    return f"{system}-{arch}"


def explain(exc: BaseException, source: str, expected: str) -> str:
    """One report line for any exception of an operator that read ``source`` (a file or
    folder) and expected ``expected`` there."""
    from ..core.errors import SkelError

    if isinstance(exc, SkelError):
        return _one_line(exc)    # core's errors name the file, the field and what was expected
    if isinstance(exc, ImportError):
        name = (getattr(exc, "name", None) or str(exc)).split(".")[0]
        if name in _BUNDLED:
            return (f"Skel could not import {name}, which its extension zip bundles: install "
                    f"the Skel zip made for this platform ({_platform()}) again from Edit > "
                    f"Preferences > Get Extensions > Install from Disk ({_one_line(exc)})")
        return f"Skel could not import {name}: {_one_line(exc)}"
    if isinstance(exc, OSError) and exc.filename:
        return f"{exc.filename}: {exc.strerror or _one_line(exc)}"
    where = source or "the input"
    return (f"{where}: expected {expected}, but Skel failed on it with "
            f"{type(exc).__name__}: {_one_line(exc) or 'no message'}")


def _guarded(method):
    """Wrap an operator's execute, invoke or modal: any exception -> one report line, the
    data-blocks made since the operator started removed, {'CANCELLED'}. Blender checks the
    number of arguments, so each kind gets a wrapper of its own signature."""

    def guard(self, context, *args):
        if method.__name__ != "modal":
            self._before = _datablocks()
        try:
            return method(self, context, *args)
        except Exception as exc:
            stop = getattr(self, "_stop", None)
            if stop is not None:          # a modal operator's timer and progress bar
                try:
                    stop(context)
                except Exception:
                    pass
            _remove_new(getattr(self, "_before", None))
            try:
                source = self._source(context)
            except Exception:             # e.g. a preferences folder that cannot be made
                source = ""
            text = explain(exc, source, self._expects)
            context.scene.skel.status = text
            self.report({'ERROR'}, text)
            return {'CANCELLED'}

    if method.__name__ == "execute":
        def run(self, context):
            return guard(self, context)
    else:
        def run(self, context, event):
            return guard(self, context, event)
    return functools.wraps(method)(run)


class _Operator:
    """What every Skel operator shares: the guard, and what its report says it reads."""

    _expects = "a file Skel reads"
    _setting = ""      # the Scene.skel path an empty filepath falls back on, as execute does

    def _source(self, context) -> str:
        raw = getattr(self, "filepath", "") or ""
        if not raw and self._setting:
            raw = getattr(context.scene.skel, self._setting)
        return bpy.path.abspath(raw)

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        for name in ("execute", "invoke", "modal"):
            if name in cls.__dict__:
                setattr(cls, name, _guarded(cls.__dict__[name]))


class SKEL_OT_import_markers(_Operator, bpy.types.Operator, ImportHelper):
    """Import a C3D or TRC marker trial as keyframed empties in a new collection"""

    _expects = "a C3D or TRC marker file"
    _setting = "marker_path"

    bl_idname = "skel.import_markers"
    bl_label = "Import Markers"
    bl_options = {'REGISTER', 'UNDO'}

    # `filepath` comes from ImportHelper; passing it runs the operator headless.
    filter_glob: StringProperty(default="*.c3d;*.trc", options={'HIDDEN'})

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = context.scene.skel.marker_path
        return super().invoke(context, event)

    def execute(self, context):
        # Heavy imports here, not at registration: enabling the add-on stays instant, and a
        # missing wheel shows up as a report on use rather than a failed registration.
        from ..core.errors import SkelError
        from ..core.pipeline import load_markers
        from .scene import build_marker_trial

        settings = context.scene.skel
        raw = self.filepath or settings.marker_path
        if not raw:
            self.report({'ERROR'}, "No marker file given: choose a .c3d or .trc file")
            return {'CANCELLED'}
        path = bpy.path.abspath(raw)  # "//" paths are relative to the .blend file
        try:
            # core warns (not fails) on files it can read but that disagree with themselves,
            # e.g. a TRC header's frame count; the user sees those as warnings in Blender.
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                markers = load_markers(path)
            for warning in caught:
                self.report({'WARNING'}, " ".join(str(warning.message).split()))
            summary = build_marker_trial(
                context.scene, markers, name=Path(path).stem, up_axis=settings.up_axis,
                marker_size=settings.marker_size, source=path)
        except SkelError as exc:
            self.report({'ERROR'}, " ".join(str(exc).split()))  # one line, always
            return {'CANCELLED'}
        settings.marker_path = path
        if not settings.chain_trial.strip():
            settings.chain_trial = path          # the trial Build Chains will most likely use
        gaps = f", {summary.n_missing} missing samples" if summary.n_missing else ""
        never = f", {summary.n_never_seen} markers never seen" if summary.n_never_seen else ""
        self.report({'INFO'},
                    f"Imported {summary.n_markers} markers x {summary.n_frames} frames into "
                    f"'{summary.collection_name}' (frames {summary.frame_start}-"
                    f"{summary.frame_end}{gaps}{never})")
        return {'FINISHED'}


class SKEL_OT_import_meshes(_Operator, bpy.types.Operator, ImportHelper):
    """Import bone and cartilage meshes (PLY, STL, OBJ in mm) into a new collection, in metres"""

    _expects = "PLY, STL or OBJ meshes in mm"

    def _paths(self) -> list[Path]:
        if self.directory and len(self.files):
            return [Path(self.directory) / f.name for f in self.files if f.name]
        return [Path(bpy.path.abspath(self.filepath))]

    def _source(self, context):
        return ", ".join(str(p) for p in self._paths())

    bl_idname = "skel.import_meshes"
    bl_label = "Import Meshes"
    bl_options = {'REGISTER', 'UNDO'}

    filter_glob: StringProperty(default="*.ply;*.stl;*.obj", options={'HIDDEN'})
    files: CollectionProperty(type=bpy.types.OperatorFileListElement,
                              options={'HIDDEN', 'SKIP_SAVE'})
    directory: StringProperty(subtype='DIR_PATH', options={'HIDDEN', 'SKIP_SAVE'})

    def execute(self, context):
        from ..core.errors import SkelError
        from ..core.io.mesh import read_mesh
        from .chains import ESTIMATE_RGBA, _mesh_object

        paths = self._paths()
        if not paths or not str(paths[0]).strip() or paths[0] == Path("."):
            self.report({'ERROR'}, "No mesh file given: choose .ply, .stl or .obj files")
            return {'CANCELLED'}
        collection = bpy.data.collections.new("Meshes")
        made = []
        try:
            for path in paths:
                mesh = read_mesh(path)
                obj = _mesh_object(path.stem, mesh, collection, None, ESTIMATE_RGBA)
                obj["skel_source"] = str(path)
                made.append(obj)
            context.scene.collection.children.link(collection)
        except (SkelError, OSError) as exc:
            for obj in made:
                data = obj.data
                bpy.data.objects.remove(obj, do_unlink=True)
                bpy.data.meshes.remove(data)
            bpy.data.collections.remove(collection)
            self.report({'ERROR'}, _one_line(exc))
            return {'CANCELLED'}
        self.report({'INFO'}, f"Imported {len(made)} mesh(es) into '{collection.name}'")
        return {'FINISHED'}


class SKEL_OT_import_chains(_Operator, bpy.types.Operator, ImportHelper):
    """Import a CHAINS.npz: every segment's Table 1 chain as parented, keyed empties, the bone
    and cartilage meshes children of the last link, one Action per correction method"""

    _expects = "a CHAINS.npz written by skel chains"
    _setting = "chains_path"

    bl_idname = "skel.import_chains"
    bl_label = "Import Chains"
    bl_options = {'REGISTER', 'UNDO'}

    filter_glob: StringProperty(default="*.npz", options={'HIDDEN'})

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = context.scene.skel.chains_path
        return super().invoke(context, event)

    def execute(self, context):
        from ..core.errors import SkelError
        from ..core.pipeline.chains import read_study

        settings = context.scene.skel
        raw = self.filepath or settings.chains_path
        if not raw:
            self.report({'ERROR'}, "No chains file given: choose a CHAINS.npz")
            return {'CANCELLED'}
        path = bpy.path.abspath(raw)
        try:
            study = read_study(path)
        except SkelError as exc:
            self.report({'ERROR'}, _one_line(exc))
            return {'CANCELLED'}
        settings.chains_path = path
        return _build_study(self, context, study)


def _build_study(op, context, study, *, found: str = ""):
    """Key ``study`` into the scene (Import Chains); ``found`` leads the status line."""
    from .chains import build_chain_study

    settings = context.scene.skel
    method = settings.method if settings.method in study.methods else study.methods[0]
    try:
        summary = build_chain_study(context.scene, study, method=method,
                                    up_axis=settings.up_axis)
    except (ValueError, KeyError) as exc:
        op.report({'ERROR'}, _one_line(exc))
        return {'CANCELLED'}
    if settings.method != method:
        settings.method = method
    settings.status = (f"{found}{summary.collection_name}: {len(summary.segments)} segments, "
                       f"methods {', '.join(summary.methods)}; showing {method}")
    op.report({'INFO'}, f"Built the chains of {', '.join(summary.segments)} in "
                        f"'{summary.collection_name}' ({summary.n_frames} frames, methods "
                        f"{', '.join(summary.methods)}; showing {method})")
    return {'FINISHED'}


class SKEL_OT_knee_flexion_sample(_Operator, bpy.types.Operator):
    """Make the knee flexion sample (synthetic MRI meshes and skin markers, every correction
    method) as a CHAINS.npz in the sample data folder and build its chains from that file;
    with the UI it shows progress and stops on Esc"""

    _expects = "a folder Skel may write the sample's CHAINS.npz into"

    def _source(self, context):
        from ..core.synth.samples import SAMPLE_DATA

        return str(sample_folder(context) / SAMPLE_DATA["chains"])

    bl_idname = "skel.knee_flexion_sample"
    bl_label = "Knee Flexion Sample"
    bl_options = {'REGISTER', 'UNDO'}

    _timer = None
    _steps = None

    def execute(self, context):
        from ..core.pipeline.chains import read_study
        from ..core.synth.samples import sample_files

        # Made once into the sample folder, then read back as a user's own file would be.
        path, _ = sample_files("knee_flexion", sample_folder(context))
        return _build_study(self, context, read_study(path))

    def invoke(self, context, event):
        from ..core.synth.samples import knee_flexion_steps

        if Path(self._source(context)).is_file():
            return self.execute(context)         # made before: nothing to wait for
        self._steps = knee_flexion_steps()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.05, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        # The user goes on working while it runs: what the guard may remove is counted from
        # the build step (modal), not from here.
        self._before = None
        return {'RUNNING_MODAL'}

    def _stop(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)

    def modal(self, context, event):
        from ..core.errors import SkelError

        if event.type == 'ESC':
            self._steps.close()   # nothing was added to the scene yet
            self._stop(context)
            context.scene.skel.status = "Knee flexion sample cancelled"
            self.report({'WARNING'}, "Knee flexion sample cancelled; nothing was added")
            return {'CANCELLED'}
        if event.type != 'TIMER':
            return {'PASS_THROUGH'}
        try:
            what, done, total = next(self._steps)
        except StopIteration as end:
            from ..core.pipeline.chains import read_study, write_study

            self._stop(context)
            self._before = _datablocks()
            path = Path(self._source(context))
            path.parent.mkdir(parents=True, exist_ok=True)
            write_study(path, end.value)
            return _build_study(self, context, read_study(path))
        except SkelError as exc:
            self._stop(context)
            self.report({'ERROR'}, _one_line(exc))
            return {'CANCELLED'}
        context.window_manager.progress_update(int(100 * done / total))
        text = f"Skel: {what} ({done}/{total}), Esc to cancel"
        context.workspace.status_text_set(text)
        context.scene.skel.status = text
        return {'RUNNING_MODAL'}


class _Cancelled(Exception):
    """Raised inside the MRI pipeline's progress callback when the user pressed Esc."""


class _InBackground(_Operator):
    """What Segment Knee MRI and Build Chains share: ``execute`` runs the work inline (headless,
    scripts); ``invoke`` runs it in a thread with a progress bar and status text, and Esc
    stops it at its next step. A subclass gives ``_title``, ``_first_step``,
    ``_inputs(context) -> (inputs, problem)``, ``_step_count(inputs)``, the static
    ``_work(inputs, state)`` (core only, no bpy) and ``_ended(context, inputs, state)``. A
    subclass of `_Operator`, so that its methods are guarded too."""

    _timer = None
    _thread = None
    _state = None
    _given = None

    def execute(self, context):
        inputs, problem = self._inputs(context)
        if problem:
            self.report({'ERROR'}, problem)
            return {'CANCELLED'}
        state = {}
        self._work(inputs, state)
        return self._ended(context, inputs, state)

    def invoke(self, context, event):
        import threading

        inputs, problem = self._inputs(context)
        if problem:
            self.report({'ERROR'}, problem)
            return {'CANCELLED'}
        self._given = inputs
        self._state = {"step": self._first_step, "done": 0, "total": self._step_count(inputs)}
        self._thread = threading.Thread(target=self._work, daemon=True,
                                        args=(inputs, self._state))
        self._thread.start()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        self._before = None          # counted from the import step (modal), as above
        return {'RUNNING_MODAL'}

    def _stop(self, context):
        if self._state is not None:
            self._state["cancel"] = True
        context.window_manager.event_timer_remove(self._timer)
        context.window_manager.progress_end()
        context.workspace.status_text_set(None)

    def modal(self, context, event):
        if event.type == 'ESC':
            self._state["cancel"] = True      # the work stops at its next step
        if event.type != 'TIMER':
            return {'RUNNING_MODAL'} if event.type == 'ESC' else {'PASS_THROUGH'}
        state = self._state
        if self._thread.is_alive():
            context.window_manager.progress_update(int(100 * state["done"] / state["total"]))
            stopping = ", stopping" if state.get("cancel") else ", Esc to cancel"
            text = f"{self._title}: {state['step']} ({state['done']}/{state['total']}){stopping}"
            context.workspace.status_text_set(text)
            context.scene.skel.status = text
            return {'RUNNING_MODAL'}
        self._stop(context)
        self._before = _datablocks()
        return self._ended(context, self._given, state)


class SKEL_OT_run_mri(_InBackground, bpy.types.Operator):
    """Segment the knee scan with the labelled template (core's MRI pipeline), write its
    outputs to the output folder and import the bone and cartilage meshes; with the UI it runs
    in the background with progress and stops on Esc"""

    bl_idname = "skel.run_mri"
    bl_label = "Segment Knee MRI"
    bl_options = {'REGISTER', 'UNDO'}

    _title, _first_step = "Skel MRI", "reading the scans"

    _expects = "a knee MRI (DICOM folder, NIfTI or NPZ) and a labelled template"

    def _source(self, context):
        return bpy.path.abspath(context.scene.skel.mri_subject)

    @staticmethod
    def _inputs(context):
        """The four paths of the MRI section; the template and the output folder fall back on
        the add-on preferences (a new folder named after the scan in the output folder)."""
        settings = context.scene.skel
        prefs = preferences(context)
        raw = {prop: getattr(settings, prop).strip() for prop in
               ("mri_subject", "mri_template_scan", "mri_template_labels", "mri_out")}
        if prefs is not None:
            raw["mri_template_scan"] = raw["mri_template_scan"] or prefs.template_scan.strip()
            raw["mri_template_labels"] = (raw["mri_template_labels"]
                                          or prefs.template_labels.strip())
        names = (("mri_subject", "a scan"), ("mri_template_scan", "a template scan"),
                 ("mri_template_labels", "template labels"))
        missing = [what for prop, what in names if not raw[prop]]
        if missing:
            return None, (f"Choose {', '.join(missing)} in the MRI section (or the template in "
                          "Edit > Preferences > Add-ons > Skel)")
        paths = {prop: Path(bpy.path.abspath(value)) for prop, value in raw.items() if value}
        if "mri_out" not in paths:
            stem = paths["mri_subject"].name.split(".")[0] or "knee"
            folder = output_folder(context)
            folder.mkdir(parents=True, exist_ok=True)
            paths["mri_out"] = next(folder / name for name in
                                    (stem, *(f"{stem}_{i}" for i in range(2, 10000)))
                                    if not (folder / name).exists())
        paths["mri_mirror"] = settings.mri_mirror
        return paths, None

    @staticmethod
    def _step_count(paths):
        return 6

    @staticmethod
    def _work(paths, state):
        """The whole pipeline (core only, no bpy): in a thread from the UI, inline headless."""
        def progress(step, done, total):
            state["step"], state["done"], state["total"] = step, done, total
            if state.get("cancel"):
                raise _Cancelled()

        try:
            # Inside the try: in a thread, a missing wheel would reach no one.
            from ..core.errors import SkelError
            from ..core.io import read_volume
            from ..core.pipeline.mri import segment_knee, write_outputs

            out = paths["mri_out"]
            if out.exists():
                raise SkelError("exists already; choose a new output folder", source=out)
            volumes = [read_volume(paths[p]) for p in
                       ("mri_subject", "mri_template_scan", "mri_template_labels")]
            result = segment_knee(*volumes, mirror_template=paths["mri_mirror"],
                                  progress=progress)
            write_outputs(out, result)
            state["result"] = result
        except _Cancelled:
            state["cancelled"] = True
        except Exception as exc:          # a thread's exception would reach no one
            state["error"] = explain(exc, str(paths["mri_subject"]),
                                     SKEL_OT_run_mri._expects)

    def _import(self, context, paths, result):
        from .chains import ESTIMATE_RGBA, _mesh_object

        collection = bpy.data.collections.new(f"MRI {paths['mri_subject'].stem}")
        for name, mesh in result.meshes.items():
            obj = _mesh_object(name, mesh, collection, None, ESTIMATE_RGBA)
            obj["skel_source"] = str(paths["mri_out"] / f"{name}.ply")
        context.scene.collection.children.link(collection)
        thickness = ", ".join(f"{name} {summary['mean_mm']:.2f} mm"
                              for name, summary in result.thickness.items())
        text = (f"Segmented {paths['mri_subject'].name}: {len(result.meshes)} meshes in "
                f"'{collection.name}', outputs in {paths['mri_out']}; mean cartilage "
                f"thickness {thickness}")
        settings = context.scene.skel
        if not settings.chain_mri.strip():
            settings.chain_mri = str(paths["mri_out"])     # what Build Chains reads next
        check = result.registration.get("check", {})
        if check and not check["passed"]:                   # kept, but said at once
            text = f"{text}. {paths['mri_out'] / 'registration_check.png'}: {check['message']}"
            settings.status = text
            self.report({'WARNING'}, text)
            return {'FINISHED'}
        settings.status = text
        self.report({'INFO'}, text)
        return {'FINISHED'}

    def _ended(self, context, paths, state):
        if state.get("error"):
            context.scene.skel.status = state["error"]
            self.report({'ERROR'}, state["error"])
            return {'CANCELLED'}
        if state.get("cancelled"):
            context.scene.skel.status = "MRI segmentation cancelled; nothing was written"
            self.report({'WARNING'}, "MRI segmentation cancelled; nothing was written")
            return {'CANCELLED'}
        return self._import(context, paths, state["result"])


# The names `skel chain`'s errors give the fields (its options), in the panel's words.
_CHAIN_FIELDS = {"--segment": "Thigh / Shank Markers", "--methods": "Methods",
                 "--reference": "Reference Frame", "--marker-map": "Marker Map",
                 "--landmarks": "Landmarks"}
# The correction options of `skel chain`'s defaults (--form, --order, --basis).
_CHAIN_OPTIONS = {"form": "harmonic", "order": 2, "basis": 2}


def _in_panel_words(exc):
    """A SkelError of `skel.pipeline.chains` with its field named as the panel names it."""
    from ..core.errors import SkelError

    if exc.field not in _CHAIN_FIELDS:
        return exc
    return SkelError(exc.reason, source=exc.source, field=_CHAIN_FIELDS[exc.field])


class SKEL_OT_build_chains(_InBackground, bpy.types.Operator):
    """Build the Table 1 chains of a trial and a Segment Knee MRI folder, as skel chain does:
    match the MRI markers to the skin markers, build the bone frames from the meshes, write
    CHAINS.npz and import its chains; with the UI it runs in the background with progress and
    stops on Esc"""

    bl_idname = "skel.build_chains"
    bl_label = "Build Chains"
    bl_options = {'REGISTER', 'UNDO'}

    _title, _first_step = "Skel Build Chains", "reading the trial"

    _expects = "a C3D or TRC trial and the output folder of Segment Knee MRI (skel mri)"

    def _source(self, context):
        return bpy.path.abspath(context.scene.skel.chain_trial)

    @staticmethod
    def _inputs(context):
        """What the Chains section says, checked and parsed: ``(inputs, None)``, or ``(None,
        what to choose)``; a value that cannot be right raises a SkelError naming its field."""
        from ..core.errors import SkelError
        from ..core.mocap.correspond import parse_marker_map
        from ..core.pipeline.chains import parse_methods
        from ..core.pipeline.correct import parse_segments

        settings = context.scene.skel
        names = (("chain_trial", "a trial"), ("chain_mri", "an MRI folder"),
                 ("chain_thigh", "the thigh markers"), ("chain_shank", "the shank markers"))
        missing = [what for prop, what in names if not getattr(settings, prop).strip()]
        if missing:
            return None, f"Choose {', '.join(missing)} in the Chains section"
        try:
            segments = parse_segments([f"thigh={settings.chain_thigh}",
                                       f"shank={settings.chain_shank}"])
            methods = parse_methods(settings.chain_methods)
            marker_map = parse_marker_map(settings.chain_marker_map.split(";"))
        except SkelError as exc:
            raise _in_panel_words(exc) from None
        trial = Path(bpy.path.abspath(settings.chain_trial.strip()))
        landmarks = settings.chain_landmarks.strip()
        overwrite = settings.chain_overwrite
        raw = settings.chain_out.strip()
        if raw:
            out = Path(bpy.path.abspath(raw))
        else:
            # As Segment Knee MRI: a new file named after the trial in the output folder.
            stem = trial.stem or "trial"
            folder = output_folder(context)
            out = next(folder / f"{name}_CHAINS.npz" for name in
                       (stem, *(f"{stem}_{i}" for i in range(2, 10000)))
                       if not (folder / f"{name}_CHAINS.npz").exists())
        if out.suffix.lower() != ".npz":
            raise SkelError(f"expected a .npz file, got {out.suffix or 'no suffix'!r}",
                            source=out, field="Chains Output")
        if out.exists() and not overwrite:      # before the work, not after it
            raise SkelError("exists already: choose another file, or tick Overwrite",
                            source=out)
        return {"trial": trial, "mri": Path(bpy.path.abspath(settings.chain_mri.strip())),
                "segments": segments, "methods": methods, "marker_map": marker_map,
                "reference": settings.chain_reference, "side": settings.chain_side,
                "landmarks": Path(bpy.path.abspath(landmarks)) if landmarks else None,
                "out": out, "overwrite": overwrite}, None

    @staticmethod
    def _step_count(inputs):
        return 3 + len(inputs["methods"])      # build_from_files' steps

    @staticmethod
    def _work(inputs, state):
        """Build and write the study (core only, no bpy): in a thread from the UI, inline
        headless."""
        def progress(step, done, total):
            state["step"], state["done"], state["total"] = step, done, total
            if state.get("cancel"):
                raise _Cancelled()

        try:
            # Inside the try: in a thread, a missing wheel would reach no one.
            from ..core.errors import SkelError
            from ..core.pipeline.chains import build_from_files, write_study

            try:
                study, report = build_from_files(
                    inputs["trial"], inputs["mri"], inputs["segments"],
                    reference=inputs["reference"], methods=inputs["methods"],
                    landmarks=inputs["landmarks"], marker_map=inputs["marker_map"],
                    side=inputs["side"], progress=progress, **_CHAIN_OPTIONS)
            except SkelError as exc:
                raise _in_panel_words(exc) from None
            inputs["out"].parent.mkdir(parents=True, exist_ok=True)
            write_study(inputs["out"], study, overwrite=inputs["overwrite"])
            state["report"], state["knee"] = report, study.knee
        except _Cancelled:
            state["cancelled"] = True
        except Exception as exc:          # a thread's exception would reach no one
            state["error"] = explain(exc, str(inputs["trial"]), SKEL_OT_build_chains._expects)

    def _import(self, context, inputs, state):
        import numpy as np

        from ..core.pipeline.chains import read_study

        out = inputs["out"]
        settings = context.scene.skel
        settings.chains_path = str(out)
        found = []
        for seg, info in state["report"].items():
            left = (f", not in the scan: {', '.join(info['unmatched'])}"
                    if info["unmatched"] else "")
            found.append(f"{seg} ({info['bone']}) {len(info['pairs'])} markers, registration "
                         f"RMS {info['rms_mm']:.2f} mm{left}")
        # Read back as Import Chains reads a user's file: what is keyed is what was written.
        result = _build_study(self, context, read_study(out),
                              found=f"Wrote {out.name}: {'; '.join(found)}. ")
        if result != {'FINISHED'}:
            return result
        for seg, info in state["report"].items():
            pairs = ", ".join(f"{mri}={mocap}" for mocap, mri in info["pairs"].items())
            self.report({'INFO'}, f"{seg}: {pairs}; registration RMS {info['rms_mm']:.2f} mm; "
                                  f"frame: {info['frame']}")
        for method, knee in state["knee"].items():
            flexion = np.asarray(knee["flexion_deg"], dtype=float)
            seen = flexion[np.isfinite(flexion)]
            span = (f"{seen.min():.1f} to {seen.max():.1f} deg" if seen.size else "no frame")
            self.report({'INFO'}, f"{method}: knee flexion {span}")
        self.report({'INFO'}, f"Wrote {out}")
        return result

    def _ended(self, context, inputs, state):
        if state.get("error"):
            context.scene.skel.status = state["error"]
            self.report({'ERROR'}, state["error"])
            return {'CANCELLED'}
        if state.get("cancelled"):
            context.scene.skel.status = "Build Chains cancelled; nothing was written"
            self.report({'WARNING'}, "Build Chains cancelled; nothing was written")
            return {'CANCELLED'}
        return self._import(context, inputs, state)


class SKEL_OT_set_method(_Operator, bpy.types.Operator):
    """Show the bone poses of another correction method on every chain (swaps the keyed
    Actions; nothing is rebuilt)"""

    bl_idname = "skel.set_method"
    bl_label = "Set Correction Method"
    bl_options = {'REGISTER', 'UNDO'}

    _expects = "chains in this scene"

    method: EnumProperty(name="Method", items=METHOD_ITEMS)

    def execute(self, context):
        from .chains import chain_roots, set_chain_method

        roots = [r for r in chain_roots(context.scene)
                 if self.method in list(r["skel_methods"])]
        if not roots:
            self.report({'ERROR'}, f"No chain in this scene has the method '{self.method}'")
            return {'CANCELLED'}
        for root in roots:
            # Here, not only in the property's update: an update callback's exception is
            # printed and swallowed by Blender, the operator would report success.
            set_chain_method(root, self.method)
        context.scene.skel.method = self.method   # its update finds every chain switched
        self.report({'INFO'}, f"Chains show the {self.method} correction "
                              f"({', '.join(r.name for r in roots)})")
        return {'FINISHED'}


class SKEL_OT_import_shapes(_Operator, bpy.types.Operator, ImportHelper):
    """Import a reconstruction (SHAPES.npz): basis shapes as shape keys, their coefficients
    keyed per frame (eq. 9), as a point cloud; with a ground truth file, the truth in red and the
    estimate aligned onto it in blue"""

    bl_idname = "skel.import_shapes"
    bl_label = "Import Shapes"
    bl_options = {'REGISTER', 'UNDO'}

    _expects = "a SHAPES.npz written by skel nrsfm (and, if given, a ground truth SHAPES.npz)"
    _setting = "shapes_path"

    filter_glob: StringProperty(default="*.npz", options={'HIDDEN'})
    truth: StringProperty(name="Ground Truth", subtype='FILE_PATH',
                          description="Optional SHAPES.npz with the true shapes")

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = context.scene.skel.shapes_path
        if not self.truth:
            self.truth = context.scene.skel.truth_path
        return super().invoke(context, event)

    def execute(self, context):
        settings = context.scene.skel
        raw = self.filepath or settings.shapes_path
        if not raw:
            self.report({'ERROR'}, "No shapes file given: choose a SHAPES.npz")
            return {'CANCELLED'}
        path = Path(bpy.path.abspath(raw))
        truth_raw = self.truth or settings.truth_path
        return _import_shapes(self, context, path, truth_raw)


def _import_shapes(op, context, path: Path, truth_raw: str):
    """Import ``path`` (and the truth ``truth_raw``, if any) into a new collection."""
    from ..core.errors import SkelError
    from ..core.pipeline.shapes import align_to, read_shapes
    from .shapes import build_shapes, remove_shapes_object

    settings = context.scene.skel
    scene = context.scene
    collection = bpy.data.collections.new(path.stem)
    try:
        estimate, _ = read_shapes(path)
        truth = read_shapes(bpy.path.abspath(truth_raw))[0] if truth_raw else None
        if truth is not None:
            estimate = align_to(estimate, truth)
        scene.collection.children.link(collection)
        names = []
        if truth is not None:
            names.append(build_shapes(scene, truth, name=f"{path.stem} truth", truth=True,
                                      collection=collection).object_name)
        names.append(build_shapes(scene, estimate, name=f"{path.stem} estimate",
                                  collection=collection).object_name)
    except BaseException as exc:
        # Whatever failed, the truth that was already built goes too: nothing half-made.
        for obj in list(collection.objects):
            remove_shapes_object(obj)
        bpy.data.collections.remove(collection)
        if not isinstance(exc, SkelError):
            raise
        op.report({'ERROR'}, _one_line(exc))
        return {'CANCELLED'}
    settings.shapes_path = str(path)
    op.report({'INFO'}, f"Imported {', '.join(names)}: {estimate.k} basis shapes, "
                        f"{len(estimate.coeffs)} frames, {estimate.points.shape[1]} points")
    return {'FINISHED'}


class SKEL_OT_render_video(_Operator, bpy.types.Operator):
    """Render the scene's chains (side-by-side views in the fixed segment's frame) or
    reconstructions to an MP4; from the UI with Blender's render progress (Esc cancels)"""

    bl_idname = "skel.render_video"
    bl_label = "Render Video"
    bl_options = {'REGISTER'}

    _expects = "a .mp4 file in a folder Skel may write"

    filepath: StringProperty(subtype='FILE_PATH', options={'SKIP_SAVE'})

    def _source(self, context):
        raw = self.filepath or context.scene.skel.video_path
        if raw.startswith("//") and not bpy.data.filepath:
            # An unsaved blend file has no folder for "//": the preferences' output folder.
            return str(output_folder(context) / raw[2:])
        return bpy.path.abspath(raw)

    def _setup(self, context):
        from .chains import chain_roots
        from .render import setup_knee_video, setup_shapes_video

        settings = context.scene.skel
        scene = context.scene
        path = self._source(context)
        if not path.lower().endswith(".mp4"):
            raise ValueError(f"the video must be a .mp4 file, got {path!r}")
        if Path(path).exists() and not settings.video_overwrite:
            raise ValueError(f"{path} exists already: choose another file, or tick Overwrite")
        Path(path).parent.mkdir(parents=True, exist_ok=True)   # an OSError names the folder
        roots = chain_roots(scene)
        if roots:
            views = [v.strip() for v in settings.views.split(",") if v.strip()]
            return setup_knee_video(scene, roots[0], path, views=views, engine=settings.engine)
        shapes = [o for o in scene.objects
                  if o.get("skel_kind") in ("shapes_estimate", "shapes_truth")]
        if shapes:
            return setup_shapes_video(scene, shapes, path, engine=settings.engine)
        raise ValueError("nothing to render: import chains or shapes first")

    def execute(self, context):
        try:
            video = self._setup(context)
            bpy.ops.render.render(animation=True, scene=video.name)
        except (ValueError, RuntimeError) as exc:
            _remove_new(self._before)     # the cameras, views and lights _setup added
            self.report({'ERROR'}, _one_line(exc))
            return {'CANCELLED'}
        path = Path(bpy.path.abspath(video.render.filepath))
        if not path.is_file() or path.stat().st_size == 0:
            _remove_new(self._before)
            self.report({'ERROR'}, f"{path}: Blender wrote no video there (see its console)")
            return {'CANCELLED'}
        self.report({'INFO'}, f"Rendered {path}")
        return {'FINISHED'}

    def invoke(self, context, event):
        try:
            video = self._setup(context)
        except ValueError as exc:
            self.report({'ERROR'}, _one_line(exc))
            return {'CANCELLED'}
        # Blender's own render job: progress in the status bar, Esc cancels.
        bpy.ops.render.render('INVOKE_DEFAULT', animation=True, scene=video.name)
        return {'FINISHED'}


SHAPES_SAMPLES = (('shoe', "Shoe", "A shoe sole bending as it rolls (K = 3 basis shapes)"),
                  ('torso', "Torso", "A torso breathing and twisting"),
                  ('face', "Face", "A face talking"))


class SKEL_OT_shapes_sample(_Operator, bpy.types.Operator):
    """Reconstruct a sample deforming shape from its tracks (non-rigid factorisation) and import
    it with its ground truth; the SHAPES.npz files are kept in the sample data folder"""

    bl_idname = "skel.shapes_sample"
    bl_label = "Shapes Sample"
    bl_options = {'REGISTER', 'UNDO'}

    _expects = "a folder Skel may write the sample's SHAPES.npz files into"

    def _source(self, context):
        return str(sample_folder(context))

    sample: EnumProperty(name="Sample", items=SHAPES_SAMPLES, default='shoe')

    def execute(self, context):
        from ..core.synth.samples import sample_files

        path, truth = sample_files(self.sample, sample_folder(context))
        return _import_shapes(self, context, path, str(truth))


class SKEL_OT_write_sample_data(_Operator, bpy.types.Operator):
    """Write the bundled sample data as files (a knee MRI with a labelled template, a knee
    flexion marker trial and its chains) into the sample data folder, and fill in the empty
    fields of the panel and of the template preferences with them"""

    bl_idname = "skel.write_sample_data"
    bl_label = "Write Sample Data"
    bl_options = {'REGISTER'}

    _expects = "a folder Skel may write the sample data into"

    def _source(self, context):
        return str(sample_folder(context))

    def execute(self, context):
        from ..core.synth.samples import write_sample_data

        paths = write_sample_data(sample_folder(context))
        settings = context.scene.skel
        for prop in ("mri_subject", "mri_template_scan", "mri_template_labels"):
            if not getattr(settings, prop).strip():
                setattr(settings, prop, str(paths[prop]))
        if not settings.marker_path.strip():
            settings.marker_path = str(paths["markers"])
        if not settings.chain_trial.strip():             # Build Chains after Segment Knee MRI
            from ..core.synth.samples import KNEE_SAMPLE_SEGMENTS

            settings.chain_trial = str(paths["markers"])
            settings.chain_thigh = settings.chain_thigh or ",".join(KNEE_SAMPLE_SEGMENTS["thigh"])
            settings.chain_shank = settings.chain_shank or ",".join(KNEE_SAMPLE_SEGMENTS["shank"])
        if not settings.chains_path.strip():
            settings.chains_path = str(paths["chains"])
        prefs = preferences(context)
        if prefs is not None:
            prefs.template_scan = prefs.template_scan or str(paths["mri_template_scan"])
            prefs.template_labels = prefs.template_labels or str(paths["mri_template_labels"])
        text = f"Wrote the sample data into {paths['chains'].parent}"
        settings.status = text
        self.report({'INFO'}, text)
        return {'FINISHED'}


def menu_import(self, context):
    self.layout.operator(SKEL_OT_import_markers.bl_idname, text="Skel Markers (.c3d, .trc)")
    self.layout.operator(SKEL_OT_import_meshes.bl_idname, text="Skel Meshes (.ply, .stl, .obj)")
    self.layout.operator(SKEL_OT_import_chains.bl_idname, text="Skel Chains (CHAINS.npz)")
    self.layout.operator(SKEL_OT_import_shapes.bl_idname, text="Skel Shapes (SHAPES.npz)")


CLASSES = (SKEL_OT_import_markers, SKEL_OT_import_meshes, SKEL_OT_run_mri, SKEL_OT_build_chains,
           SKEL_OT_import_chains, SKEL_OT_knee_flexion_sample, SKEL_OT_set_method,
           SKEL_OT_import_shapes, SKEL_OT_shapes_sample, SKEL_OT_write_sample_data,
           SKEL_OT_render_video)
