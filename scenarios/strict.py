"""The base of every scenario model: frozen, strict, finite; and the rule that keeps a
resolved scenario's dump as it was before a field was added."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Strict(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)  # NaN or inf: refused at once


def without_defaults(model: BaseModel, data: dict, fields: tuple[str, ...]) -> dict:
    """`data` (the model's dump) without those of `fields` that hold their default: a field
    added to the schema leaves the dump of a scenario that does not use it unchanged (its
    digest, and every sweep keyed by it)."""
    for name in fields:
        info = type(model).model_fields[name]
        default = info.get_default(call_default_factory=True)
        if getattr(model, name) == default:
            data.pop(name, None)
    return data


def without_none(data: dict) -> dict:
    """A dump without its unset optional fields (an override or a filter says only what it sets)."""
    return {k: v for k, v in data.items() if v is not None}
