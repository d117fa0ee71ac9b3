"""The one base of tapjump's configuration dataclasses.

Every configuration (tracker, analysis, simulator, renderer, paper, demo,
benchmarks) is a dataclass deriving from :class:`Config`, which gives them the
same plain-JSON round trip, the same refusal of unknown keys and validated
copies.  Outputs save their configuration beside them as JSON.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import ClassVar

from tapjump.errors import ParameterError, SequenceError
from tapjump.files import atomic_write_text

__all__ = ["Config"]


def _plain(value):
    """Tuples (at any depth) as lists, so that ``to_dict`` is plain JSON."""
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _tuples(value):
    """Lists (at any depth) as tuples: the inverse of :func:`_plain` for tuple fields."""
    if isinstance(value, (tuple, list)):
        return tuple(_tuples(v) for v in value)
    return value


class Config:
    """Mixin for configuration dataclasses.

    Subclasses are dataclasses; they may set

    * ``_what``: how error messages name them (``"tracker parameters"``);
    * ``_tuple_fields``: fields held as tuples (JSON gives lists back);
    * ``_schema``: a tag written into saved JSON and ignored on reading;
    * ``_ignore_unknown``: accept and drop unknown keys (configs of old outputs);

    and override :meth:`validate`, which :meth:`replace` and :meth:`from_dict` call,
    ``_coerce`` (JSON values into field values) and ``_upgrade`` (fill in what a
    configuration saved by an older version lacks; :meth:`from_dict` only).
    """

    _what: ClassVar[str] = "parameters"
    _tuple_fields: ClassVar[tuple[str, ...]] = ()
    _schema: ClassVar[str | None] = None
    _ignore_unknown: ClassVar[bool] = False

    # ------------------------------------------------------------------ hooks
    def validate(self) -> None:
        """Raise :class:`~tapjump.errors.ParameterError` for a value that cannot work."""

    @classmethod
    def _upgrade(cls, kw: dict) -> dict:
        """Fill in fields a saved configuration lacks with the values it was made with."""
        return kw

    @classmethod
    def _coerce(cls, kw: dict) -> dict:
        """Turn JSON values into field values (lists into tuples for ``_tuple_fields``)."""
        for key in cls._tuple_fields:
            if kw.get(key) is not None:
                kw[key] = _tuples(kw[key])
        return kw

    # ------------------------------------------------------------------ API
    @classmethod
    def field_names(cls) -> list[str]:
        """Names of the fields, in declaration order."""
        return [f.name for f in dataclasses.fields(cls)]

    @classmethod
    def _checked(cls, d: dict) -> dict:
        names = set(cls.field_names())
        unknown = sorted(set(d) - names)
        if unknown and not cls._ignore_unknown:
            raise ParameterError(f"unknown {cls._what} {unknown}; valid names: {sorted(names)}")
        return cls._coerce({k: v for k, v in d.items() if k in names})

    def to_dict(self) -> dict:
        """Every field as plain JSON values (tuples as lists)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict):
        """Build from :meth:`to_dict` output; unknown keys raise :class:`~tapjump.errors.ParameterError`."""
        d = dict(d)
        d.pop("schema", None)
        obj = cls(**cls._upgrade(cls._checked(d)))
        obj.validate()
        return obj

    def replace(self, **changes):
        """A copy with some fields changed, validated again."""
        obj = dataclasses.replace(self, **self._checked(changes))
        obj.validate()
        return obj

    def to_json(self) -> str:
        """JSON text of :meth:`to_dict` (with the schema tag, if any)."""
        d = self.to_dict()
        if self._schema:
            d = {"schema": self._schema, **d}
        return json.dumps(d, indent=2, sort_keys=self._schema is None)

    def save(self, path) -> Path:
        """Write :meth:`to_json` to ``path`` atomically; return the path."""
        path = Path(path)
        atomic_write_text(path, self.to_json() + "\n")
        return path

    @classmethod
    def load(cls, path):
        """Read a file written by :meth:`save`."""
        try:
            d = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise SequenceError(path, f"cannot read {cls._what} ({exc})",
                                f"give a JSON file written by {cls.__name__}.save") from None
        if not isinstance(d, dict):
            raise SequenceError(path, f"{cls._what} must be a JSON object", f"give a file written by {cls.__name__}.save")
        return cls.from_dict(d)
