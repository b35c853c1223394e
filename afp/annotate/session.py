"""The editable state of one episode: instance layers, points per key frame, undo/redo, autosave.

The *document* (layers, points per frame and layer, instruction) is small JSON: it is what undo/redo
snapshots and what is autosaved after every change, atomically, to ``<out>/.afp_sessions/<scenario>/
<episode>/session.json``; propagated alphas and the priors of correction key frames go beside it in
``propagated.npz`` and ``priors.npz``. Reopening the same source with the same output folder restores
all of it. Key-frame alphas are not stored: they are recomputed from the points (deterministic), cached.

A *key frame* of a layer is a frame where that layer has at least one point. A point added on a frame
that already has a propagated mask makes a correction key frame: the propagated mask becomes its prior,
so one negative click removes a leak without redrawing the whole object.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from afp.annotate.export import export_episode, merge_layers, safe_name, write_mask_store
from afp.annotate.propagate import KeyFrame, Propagator
from afp.annotate.segment import Segmenter
from afp.annotate.sources import FrameSource
from afp.atomic import atomic_write_bytes
from afp.errors import UserError

# Saturated colours that stay visible over typical scenes; cyan first (rarer in scenes than red or green).
PALETTE = ["#00e5ff", "#ffe119", "#f032e6", "#3cb44b", "#f58231", "#4363d8", "#e6194b", "#bfef45", "#911eb4", "#fabed4"]
MAX_UNDO = 200
MAX_POINTS_PER_FRAME = 200
MAX_LAYERS = 32
SESSION_FORMAT = "afp-annotate-session"


class SessionError(UserError, ValueError):
    """An edit that cannot be applied; the message is shown in the page."""


@dataclass
class StoreTarget:
    """Where Save also writes a mask store, and under which episode index and camera name."""

    root: Path
    episode_index: int
    camera: str


class Session:
    """One episode being annotated. All public methods are thread-safe (one re-entrant lock)."""

    def __init__(self, source: FrameSource, out_dir: str | Path, *, scenario: str, episode: str,
                 segmenter: Segmenter, propagator: Propagator, store: StoreTarget | None = None,
                 autosave: bool = True) -> None:
        self.source = source
        self.out_dir = Path(out_dir).resolve()
        self.scenario = safe_name(scenario, "scenario")
        self.episode = safe_name(episode, "episode")
        self.segmenter = segmenter
        self.propagator = propagator
        self.store = store
        self.autosave = autosave
        self.lock = threading.RLock()
        self.doc: dict = {"layers": [], "points": {}, "instruction": "", "next_layer": 1}
        self.undo_stack: list[str] = []
        self.redo_stack: list[str] = []
        self.propagated: dict[str, np.ndarray] = {}  # layer id -> [T, H, W] float16
        self.propagated_from: str | None = None  # digest of the document's points when propagated
        self.priors: dict[str, np.ndarray] = {}  # "frame:layer" -> [H, W] float16
        self._key_cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._chain_cache: dict = {}
        self.saved_at: float | None = None
        self.last_save: dict | None = None
        self.restored = self._restore()
        if not self.doc["layers"]:
            self._add_layer("object")

    # -- paths and persistence --------------------------------------------------------------------
    @property
    def session_dir(self) -> Path:
        return self.out_dir / ".afp_sessions" / self.scenario / self.episode

    def _fingerprint(self) -> dict:
        h, w = self.source.size
        return {"n_frames": self.source.n_frames, "size": [h, w], "source": self.source.describe().get("path")}

    def _restore(self) -> bool:
        path = self.session_dir / "session.json"
        if not path.exists():
            return False
        try:
            data = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SessionError(f"autosaved session {path} is unreadable ({e}); move it away to start fresh") from e
        fp = data.get("fingerprint", {})
        mine = self._fingerprint()
        if fp.get("n_frames") != mine["n_frames"] or fp.get("size") != mine["size"]:
            raise SessionError(
                f"autosaved session {path} was made for {fp.get('n_frames')} frames of {fp.get('size')}, but this "
                f"source has {mine['n_frames']} frames of {mine['size']}; use another --out or --episode name")
        self.doc = data["doc"]
        for name, target in (("propagated.npz", self.propagated), ("priors.npz", self.priors)):
            path = self.session_dir / name
            if path.exists():
                with np.load(path) as z:
                    target.update({k: z[k] for k in z.files})
        self.propagated_from = data.get("propagated_from") if self.propagated else None
        return True

    def _autosave_doc(self) -> None:
        if not self.autosave:
            return
        data = {"format": SESSION_FORMAT, "version": 1, "fingerprint": self._fingerprint(), "doc": self.doc,
                "propagated_from": self.propagated_from, "backends": self.backends(), "updated": time.time()}
        atomic_write_bytes(self.session_dir / "session.json", json.dumps(data, indent=1).encode())

    def _autosave_arrays(self, which: str = "propagated") -> None:
        """``propagated.npz`` (after a propagation) or ``priors.npz`` (when a correction key frame starts)."""
        if not self.autosave:
            return
        arrays = self.propagated if which == "propagated" else self.priors
        buf = io.BytesIO()
        np.savez_compressed(buf, **{k: v.astype(np.float16) for k, v in arrays.items()})
        atomic_write_bytes(self.session_dir / f"{which}.npz", buf.getvalue())

    # -- undo / redo ----------------------------------------------------------------------------------
    def _commit(self, mutate: Callable[[dict], None]) -> None:
        """Apply ``mutate`` to a copy of the document; keep the old one for undo; autosave."""
        with self.lock:
            before = json.dumps(self.doc)
            new = copy.deepcopy(self.doc)
            mutate(new)
            if json.dumps(new) == before:
                return
            self.undo_stack.append(before)
            del self.undo_stack[:-MAX_UNDO]
            self.redo_stack.clear()
            self.doc = new
            self._autosave_doc()

    def undo(self) -> bool:
        return self._step_history(self.undo_stack, self.redo_stack)

    def redo(self) -> bool:
        return self._step_history(self.redo_stack, self.undo_stack)

    def _step_history(self, take: list[str], keep: list[str]) -> bool:
        """Undo or redo: the document on top of ``take`` becomes current, the current one goes onto ``keep``."""
        with self.lock:
            if not take:
                return False
            keep.append(json.dumps(self.doc))
            self.doc = json.loads(take.pop())
            self._autosave_doc()
            return True

    # -- layers ---------------------------------------------------------------------------------------
    def _layer(self, layer_id: str, doc: dict | None = None) -> dict:
        for layer in (doc or self.doc)["layers"]:
            if layer["id"] == layer_id:
                return layer
        raise SessionError(f"no layer with id {layer_id!r}")

    def _add_layer(self, name: str) -> str:
        n = self.doc["next_layer"]
        lid = f"L{n}"
        self.doc["layers"].append({"id": lid, "name": name, "visible": True, "color": PALETTE[(n - 1) % len(PALETTE)]})
        self.doc["next_layer"] = n + 1
        return lid

    def add_layer(self, name: str) -> str:
        name = _clean_layer_name(name)
        with self.lock:
            if len(self.doc["layers"]) >= MAX_LAYERS:
                raise SessionError(f"at most {MAX_LAYERS} layers per episode")
            if any(layer["name"] == name for layer in self.doc["layers"]):
                raise SessionError(f"a layer named {name!r} already exists")
            out: list[str] = []

            def m(doc: dict) -> None:
                n = doc["next_layer"]
                out.append(f"L{n}")
                doc["layers"].append({"id": f"L{n}", "name": name, "visible": True,
                                      "color": PALETTE[(n - 1) % len(PALETTE)]})
                doc["next_layer"] = n + 1

            self._commit(m)
            return out[0]

    def rename_layer(self, layer_id: str, name: str) -> None:
        name = _clean_layer_name(name)
        with self.lock:
            if any(l["name"] == name and l["id"] != layer_id for l in self.doc["layers"]):
                raise SessionError(f"a layer named {name!r} already exists")
            self._layer(layer_id)
            self._commit(lambda d: self._layer(layer_id, d).update(name=name))

    def set_visible(self, layer_id: str, visible: bool) -> None:
        with self.lock:
            self._layer(layer_id)
            self._commit(lambda d: self._layer(layer_id, d).update(visible=bool(visible)))

    def delete_layer(self, layer_id: str) -> None:
        with self.lock:
            self._layer(layer_id)
            if len(self.doc["layers"]) == 1:
                raise SessionError("an episode needs at least one layer; rename this one instead")

            def m(d: dict) -> None:
                d["layers"] = [l for l in d["layers"] if l["id"] != layer_id]
                for f in list(d["points"]):
                    d["points"][f].pop(layer_id, None)
                    if not d["points"][f]:
                        del d["points"][f]

            self._commit(m)

    # -- points ---------------------------------------------------------------------------------------
    def _check_frame(self, frame: int) -> int:
        if not isinstance(frame, int) or not 0 <= frame < self.source.n_frames:
            raise SessionError(f"frame must be an integer in 0..{self.source.n_frames - 1}, got {frame!r}")
        return frame

    def add_point(self, frame: int, layer_id: str, x: float, y: float, label: int) -> None:
        frame = self._check_frame(frame)
        h, w = self.source.size
        try:
            x, y = float(x), float(y)
        except (TypeError, ValueError) as e:
            raise SessionError(f"point coordinates must be numbers, got x={x!r} y={y!r}") from e
        if not (0 <= x < w and 0 <= y < h):
            raise SessionError(f"point ({x:.1f}, {y:.1f}) is outside the {w}x{h} frame")
        if label not in (0, 1):
            raise SessionError(f"label must be 1 (positive) or 0 (negative), got {label!r}")
        with self.lock:
            self._layer(layer_id)
            existing = self.doc["points"].get(str(frame), {}).get(layer_id, [])
            if len(existing) >= MAX_POINTS_PER_FRAME:
                raise SessionError(f"at most {MAX_POINTS_PER_FRAME} points per frame and layer")
            key = f"{frame}:{layer_id}"
            if not existing and layer_id in self.propagated:
                # A correction on a propagated frame starts from what propagation gave there.
                self.priors[key] = self.propagated[layer_id][frame].astype(np.float16)
                self._autosave_arrays("priors")
            elif not existing and key in self.priors:
                self.priors.pop(key)
                self._autosave_arrays("priors")
            self._commit(lambda d: d["points"].setdefault(str(frame), {}).setdefault(layer_id, []).append(
                [round(x, 2), round(y, 2), int(label)]))

    def clear_points(self, frame: int, layer_id: str) -> None:
        frame = self._check_frame(frame)
        with self.lock:
            self._layer(layer_id)

            def m(d: dict) -> None:
                d["points"].get(str(frame), {}).pop(layer_id, None)
                if str(frame) in d["points"] and not d["points"][str(frame)]:
                    del d["points"][str(frame)]

            self._commit(m)

    def set_instruction(self, text: str) -> None:
        if not isinstance(text, str) or len(text) > 2000:
            raise SessionError("the instruction must be text of at most 2000 characters")
        self._commit(lambda d: d.update(instruction=text))

    # -- masks ----------------------------------------------------------------------------------------
    def points(self, frame: int, layer_id: str, doc: dict | None = None) -> list[tuple[float, float, int]]:
        doc = self.doc if doc is None else doc
        return [tuple(p) for p in doc["points"].get(str(frame), {}).get(layer_id, [])]  # type: ignore[misc]

    def key_frames(self, layer_id: str | None = None) -> list[int]:
        with self.lock:
            return sorted(int(f) for f, per in self.doc["points"].items()
                          if (layer_id is None and per) or (layer_id in per and per[layer_id]))

    def key_alpha(self, frame: int, layer_id: str, doc: dict | None = None) -> np.ndarray:
        pts = self.points(frame, layer_id, doc)
        prior = self.priors.get(f"{frame}:{layer_id}")
        h = hashlib.sha1(repr((frame, pts, self.segmenter.name)).encode())
        if prior is not None:
            h.update(np.ascontiguousarray(prior).tobytes())
        key = h.hexdigest()
        with self.lock:
            if key in self._key_cache:
                self._key_cache.move_to_end(key)
                return self._key_cache[key]
        alpha = self.segmenter.segment(self.source.frame(frame), pts,
                                       prior=None if prior is None else prior.astype(np.float32))
        with self.lock:
            self._key_cache[key] = alpha
            while len(self._key_cache) > 256:
                self._key_cache.popitem(last=False)
        return alpha

    def layer_mask(self, frame: int, layer_id: str, doc: dict | None = None,
                   propagated: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """One layer's mask; ``doc``/``propagated`` pin a snapshot (a save must not mix two edits)."""
        frame = self._check_frame(frame)
        if self.points(frame, layer_id, doc):
            return self.key_alpha(frame, layer_id, doc)
        with self.lock:
            prop = (self.propagated if propagated is None else propagated).get(layer_id)
        if prop is not None:
            return prop[frame].astype(np.float32)
        return np.zeros(self.source.size, np.float32)

    def points_digest(self) -> str:
        return hashlib.sha1(json.dumps(self.doc["points"], sort_keys=True).encode()).hexdigest()

    def propagation_stale(self) -> bool:
        with self.lock:
            return bool(self.propagated) and self.propagated_from != self.points_digest()

    def propagate(self, progress: Callable[[int, int, str], None] | None = None) -> None:
        """Propagate every layer that has key frames; layers without any get all-zero masks."""
        with self.lock:
            doc = self.doc  # a snapshot: edits replace self.doc, never change it in place
            layers = [l["id"] for l in doc["layers"]]
            digest = self.points_digest()
            plan = {lid: self.key_frames(lid) for lid in layers}
        if not any(plan.values()):
            raise SessionError("no points yet: click on the object in some frame before propagating")
        n, (h, w) = self.source.n_frames, self.source.size
        total_layers = sum(1 for v in plan.values() if v)
        results: dict[str, np.ndarray] = {}
        done_layers = 0
        for lid, frames in plan.items():
            if not frames:
                results[lid] = np.zeros((n, h, w), np.float16)
                continue
            keys = {f: KeyFrame(self.key_alpha(f, lid, doc), tuple(self.points(f, lid, doc))) for f in frames}

            def sub(done: int, total: int, msg: str, _base=done_layers) -> None:
                if progress:
                    progress(_base * 1000 + int(1000 * done / max(total, 1)), total_layers * 1000, msg)

            kwargs = {"cache": self._chain_cache} if hasattr(self.propagator, "run_chain") else {}
            out = self.propagator.propagate(self.source.frame, n, keys, sub, **kwargs)
            results[lid] = np.clip(out, 0.0, 1.0).astype(np.float16)
            done_layers += 1
        with self.lock:
            self.propagated = results
            self.propagated_from = digest
            if len(self._chain_cache) > 64:
                self._chain_cache.clear()
            self._autosave_arrays()
            self._autosave_doc()

    # -- saving ---------------------------------------------------------------------------------------
    def backends(self) -> dict:
        return {"segmenter": self.segmenter.name, "propagator": self.propagator.name,
                "segmenter_checkpoint": getattr(self.segmenter, "checkpoint", None),
                "propagator_checkpoint": getattr(self.propagator, "checkpoint", None)}

    def all_masks(self, doc: dict | None = None, propagated: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Layer name -> [T, H, W] float32 for export: key frames from points, the rest propagated."""
        n = self.source.n_frames
        with self.lock:
            doc = self.doc if doc is None else doc
            propagated = self.propagated if propagated is None else propagated
            layers = list(doc["layers"])
        out = {}
        for layer in layers:
            arr = np.zeros((n, *self.source.size), np.float32)
            for f in range(n):
                arr[f] = self.layer_mask(f, layer["id"], doc, propagated)
            out[layer["name"]] = arr
        return out

    def save(self, *, mask_store: bool = False) -> dict:
        """Write the episode (and optionally the mask store). Concurrent saves are serialised by export."""
        with self.lock:  # one snapshot: edits made while the masks are computed belong to the next save
            doc = copy.deepcopy(self.doc)
            propagated = self.propagated  # replaced, never changed in place, by propagate()
            stale = self.propagation_stale()
            if not self.key_frames():
                raise SessionError("nothing to save yet: no layer has any points")
            if not self.propagated and self.source.n_frames > 1 and len(self.key_frames()) < self.source.n_frames:
                raise SessionError("propagate before saving: frames without key frames have no masks yet")
        masks = self.all_masks(doc, propagated)
        meta = {
            "format": "afp-annotation", "version": 1, "tool": "afp annotate",
            "source": self.source.describe() | {"n_frames": self.source.n_frames, "size": list(self.source.size)},
            "backends": self.backends(), "instruction": doc["instruction"],
            "layers": [{"name": l["name"], "color": l["color"], "visible": l["visible"],
                        "key_frames": sorted(int(f) for f, per in doc["points"].items() if l["id"] in per)}
                       for l in doc["layers"]],
            "points": {f: {self._layer(lid, doc)["name"]: pts for lid, pts in per.items()}
                       for f, per in doc["points"].items()},
            "propagation_stale": stale, "saved": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "save_id": uuid.uuid4().hex,
        }
        folder = export_episode(self.out_dir, self.scenario, self.episode, self.source.frame, self.source.n_frames,
                                masks, doc["instruction"], meta)
        result = {"folder": str(folder), "frames": self.source.n_frames, "layers": list(masks),
                  "backends": self.backends(), "propagation_stale": stale, "save_id": meta["save_id"]}
        if mask_store:
            if self.store is None:
                raise SessionError("no mask store configured (start with --mask-store DIR, or open a LeRobot dataset)")
            merged = merge_layers(list(masks.values()))
            path = write_mask_store(self.store.root, self.store.episode_index, self.store.camera, merged,
                                    meta={"backends": self.backends(), "instruction": doc["instruction"]})
            result["mask_store"] = str(path)
        with self.lock:
            self.saved_at = time.time()
            self.last_save = result
        return result

    # -- view -----------------------------------------------------------------------------------------
    def state(self) -> dict:
        with self.lock:
            return {
                "doc": copy.deepcopy(self.doc), "n_frames": self.source.n_frames, "size": list(self.source.size),
                "scenario": self.scenario, "episode": self.episode,
                "source": self.source.describe() | {"name": self.source.name},
                "key_frames": self.key_frames(), "propagated": bool(self.propagated),
                "propagation_stale": self.propagation_stale(), "can_undo": bool(self.undo_stack),
                "can_redo": bool(self.redo_stack), "backends": self.backends(), "restored": self.restored,
                "last_save": self.last_save, "out_dir": str(self.out_dir),
                "mask_store": None if self.store is None else str(self.store.root),
            }


def _clean_layer_name(name: object) -> str:
    if not isinstance(name, str) or not name.strip():
        raise SessionError("a layer name must be non-empty text")
    name = " ".join(name.split())
    if len(name) > 60:
        raise SessionError("a layer name must be at most 60 characters")
    return name
