"""One family of result objects: dataclasses with a JSON-safe :meth:`ResultMixin.to_dict`.

Every result of the library (a gamma sweep, Algorithm 1, a registration, a sketch on another
face, a barycentric map) shares the field names ``weights``, ``gammas``, ``rms``,
``best_index`` (a Python ``int`` for one sketch), ``best_gamma`` (a ``float``),
``best_weights``, ``names``, ``units``; and :meth:`ResultMixin.to_dict` turns one into plain
lists, floats, ints and strings that ``json.dumps`` takes as they are (NaN and Inf become
``None``, so the JSON is standard).
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np
import torch

__all__ = ["ResultMixin", "jsonable"]

_SKIP = object()


def jsonable(value):
    """``value`` as plain JSON data: tensors and arrays -> (nested) lists, numpy scalars ->
    Python numbers, NaN/Inf -> ``None``, dicts/lists/tuples converted item by item. Objects
    with no JSON form (a mesh, a solver) come back as the sentinel that :meth:`to_dict` drops.

    Example:
        >>> jsonable({"w": torch.tensor([0.5, float("nan")]), "k": np.int64(3)})
        {'w': [0.5, None], 'k': 3}
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu()
        value = value.double().numpy() if value.is_floating_point() else value.numpy()
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f":
            value = value.astype(np.float64)
            return np.where(np.isfinite(value), value, None).tolist() if value.size else []
        if value.dtype.kind in "biu":
            return value.tolist()
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, dict):
        out = {str(k): jsonable(v) for k, v in value.items()}
        return {k: v for k, v in out.items() if v is not _SKIP}
    if isinstance(value, (list, tuple)):
        return [v for v in (jsonable(x) for x in value) if v is not _SKIP]
    return _SKIP


class ResultMixin:
    """The base of the result dataclasses: :meth:`to_dict`.

    A subclass lists in ``dict_exclude`` the fields that are too big or have no JSON form
    (meshes, a fitted space); fields whose name starts with ``_`` are left out too.
    """

    dict_exclude: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict:
        """The fields as JSON-safe data (see :func:`jsonable`), ``dict_exclude`` left out."""
        names = (
            [f.name for f in dataclasses.fields(self)]
            if dataclasses.is_dataclass(self)
            else list(vars(self))
        )
        out = {}
        for name in names:
            if name.startswith("_") or name in self.dict_exclude:
                continue
            value = jsonable(getattr(self, name))
            if value is not _SKIP:
                out[name] = value
        return out
