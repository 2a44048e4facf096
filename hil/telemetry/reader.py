"""Read a telemetry ``.rrd`` back into numpy arrays, with Rerun's own reader (``rerun.chunk.RrdReader``).

``read_recording(path)`` returns a :class:`Recording`: a dict from entity path to
``(t_ns, values)`` where ``t_ns`` is the ``sim_time`` of each sample in integer nanoseconds and
``values`` the scalars, both sorted by ``sim_time`` (stable, so equal times keep their logging
order). Rerun's own entities (paths beginning with ``/__``) and static data are skipped.
Text logs (the node states) are in ``Recording.texts``; the ids found are attributes.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import HilError
from .blueprint import SIM_TIMELINE, WALL_TIMELINE

if TYPE_CHECKING:
    import pyarrow as pa

_SCALARS = "Scalars:scalars"
_TEXT = "TextLog:text"


class Recording(dict):
    """``{entity_path: (t_ns, values)}`` plus what else the file says about the recording."""

    path: Path
    application_id: str | None
    recording_id: str | None
    recording_ids: list[str]
    blueprint_ids: list[str]
    blueprint_entities: list[str]
    view_names: list[str]
    view_queries: list[str]
    texts: dict[str, list[tuple[int, str]]]
    wall_ns: dict[str, np.ndarray]

    @property
    def has_blueprint(self) -> bool:
        return bool(self.blueprint_entities)

    def entities(self, prefix: str = "/") -> list[str]:
        return sorted(e for e in self if e.startswith(prefix))


@dataclass
class _Acc:
    t: list[np.ndarray] = field(default_factory=list)
    w: list[np.ndarray] = field(default_factory=list)
    v: list[np.ndarray] = field(default_factory=list)


def read_recording(path: str | Path, *, recording_id: str | None = None) -> Recording:
    """Every scalar entity of the recording in ``path``, sorted by ``sim_time``.

    A file holding several recordings is refused unless ``recording_id`` picks one.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise HilError(f"no such recording file: {path}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no footer" notes on files from a streaming server
        try:
            reader = RrdReader(path)
            recordings = reader.recordings()
            blueprints = reader.blueprints()
        except Exception as exc:
            raise HilError(f"cannot read {path} as a Rerun recording: {exc}") from None
        if not recordings:
            raise HilError(f"{path} holds no Rerun recording")
        if recording_id is not None:
            chosen = [r for r in recordings if r.recording_id == recording_id]
            if not chosen:
                raise HilError(f"{path} has no recording {recording_id!r}")
            store = chosen[0]
        elif len({r.recording_id for r in recordings}) > 1:
            ids = ", ".join(sorted({r.recording_id for r in recordings}))
            raise HilError(f"{path} holds several recordings ({ids}); pick one")
        else:
            store = recordings[0]
        chunks = list(reader.stream(store=store))
        bp_entities: list[str] = []
        view_names: list[str] = []
        view_queries: list[str] = []
        for bp in blueprints:
            for c in reader.stream(store=bp):
                bp_entities.append(c.entity_path)
                rb = c.to_record_batch()
                if "ViewBlueprint:display_name" in rb.schema.names:
                    for item in rb.column("ViewBlueprint:display_name").to_pylist():
                        if item:
                            view_names.extend(item if isinstance(item, list) else [item])
                if "ViewContents:query" in rb.schema.names:
                    for item in rb.column("ViewContents:query").to_pylist():
                        view_queries.extend(item or [])

    scalars: dict[str, _Acc] = {}
    texts: dict[str, list[tuple[int, int, str]]] = {}
    for chunk in chunks:
        ent = chunk.entity_path
        if ent.startswith("/__") or chunk.is_static or chunk.num_rows == 0:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if SIM_TIMELINE not in names:
            continue
        t = _as_int64(rb.column(SIM_TIMELINE))
        w = _as_int64(rb.column(WALL_TIMELINE)) if WALL_TIMELINE in names else np.zeros_like(t)
        if _SCALARS in names:
            col = rb.column(_SCALARS)
            keep = np.asarray(pc.and_(pc.is_valid(col), pc.greater(pc.list_value_length(col), 0))
                              .fill_null(False))
            t_k, w_k = t[keep], w[keep]
            first = pc.list_element(col.filter(pa.array(keep)), 0)
            values = first.to_numpy(zero_copy_only=False).astype(np.float64)
            acc = scalars.setdefault(ent, _Acc())
            acc.t.append(t_k)
            acc.w.append(w_k)
            acc.v.append(values)
        if _TEXT in names:
            for ti, wi, item in zip(t.tolist(), w.tolist(), rb.column(_TEXT).to_pylist(), strict=True):
                if item:
                    texts.setdefault(ent, []).append((ti, wi, item[0]))

    out = Recording()
    out.path = path
    out.application_id = store.application_id
    out.recording_id = store.recording_id
    out.recording_ids = sorted({r.recording_id for r in recordings})
    out.blueprint_ids = [b.recording_id for b in blueprints]
    out.blueprint_entities = bp_entities
    out.view_names = view_names
    out.view_queries = view_queries
    out.wall_ns = {}
    for ent, acc in sorted(scalars.items()):
        t = np.concatenate(acc.t)
        order = np.argsort(t, kind="stable")
        out[ent] = (t[order], np.concatenate(acc.v)[order])
        out.wall_ns[ent] = np.concatenate(acc.w)[order]
    out.texts = {}
    for ent, rows in sorted(texts.items()):
        rows.sort(key=lambda r: r[0])
        out.texts[ent] = [(ti, text) for ti, _, text in rows]
    return out


def _as_int64(col: pa.Array | pa.ChunkedArray) -> np.ndarray:
    import pyarrow as pa

    return np.asarray(col.cast(pa.int64()).to_numpy(zero_copy_only=False), dtype=np.int64)
