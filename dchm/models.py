"""Where models live and how they are named: the model folder, by name, never by path.

A model folder holds ``<name>.onnx`` files, each with its model card ``<name>.json``
(docs/ARCHITECTURE.md). A model is chosen by its *name* (the file stem): names are
``MODEL_NAME_PATTERN`` (letters, digits, ``_``, ``-``; no dots or slashes), and a name is
looked up in the folder's listing, so no name can reach a file outside the folder.

The shipped models are found whether the package runs from a source checkout
(``<repo>/models``) or from a wheel (``dchm/shipped_models``, package data).
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = [
    "MODEL_NAME_PATTERN",
    "ModelNameError",
    "SHIPPED_MODELS_DIR",
    "available_models",
    "model_file",
    "shipped_model",
    "valid_model_name",
]

#: Allowed model names: 1 to 64 of letters, digits, ``_`` and ``-``.
MODEL_NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_NAME_RE = re.compile(MODEL_NAME_PATTERN)


class ModelNameError(ValueError):
    """A model name that is malformed or names no model of the folder."""


def _shipped_dir() -> Path:
    installed = Path(__file__).resolve().parent / "shipped_models"
    if installed.is_dir():
        return installed
    return Path(__file__).resolve().parents[1] / "models"


#: The shipped models: ``dchm/shipped_models`` when installed, else ``<repo>/models``.
SHIPPED_MODELS_DIR = _shipped_dir()


def valid_model_name(name: object) -> bool:
    return isinstance(name, str) and bool(_NAME_RE.fullmatch(name))


def available_models(folder: str | Path) -> list[str]:
    """Names of the ``*.onnx`` files in ``folder`` that have a card beside them, sorted."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    names = {p.name for p in folder.iterdir()}
    return sorted(n[:-5] for n in names
                  if n.endswith(".onnx") and valid_model_name(n[:-5]) and f"{n[:-5]}.json" in names)


def model_file(folder: str | Path, name: object) -> Path:
    """The ONNX file of model ``name`` in ``folder``.

    Raises :class:`ModelNameError` when ``name`` is not a model name (``../x``,
    ``/etc/passwd``) or no such model (with its card) is in the folder; nothing is opened.
    """
    if not valid_model_name(name):
        raise ModelNameError(f"model name {str(name)[:80]!r}: expected 1 to 64 of A-Z a-z 0-9 "
                             "_ - (a model of the service's model folder, not a path)")
    have = available_models(folder)
    if name not in have:
        raise ModelNameError(f"no model {name!r} in the model folder; available: {have}")
    return Path(folder) / f"{name}.onnx"


def card_task(card: Path) -> str | None:
    """The ``task`` a model card names (``"depth"`` when it names none: depth cards have
    no task field), or ``None`` when the card cannot be read."""
    try:
        import json

        data = json.loads(card.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    task = data.get("task", "depth")
    return task if isinstance(task, str) else None


def is_depth_card(card: Path) -> bool:
    """Whether a model card describes a depth network (cards of other models, such as the
    person-box detector, name their ``task``; depth cards have none or ``"depth"``)."""
    try:
        import json

        data = json.loads(card.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("task", "depth") == "depth"


def shipped_model(folder: str | Path | None = None) -> Path | None:
    """The first depth model (by name) of ``folder`` (default: the shipped models), or
    ``None``; models whose card names another task are skipped."""
    folder = Path(folder) if folder is not None else SHIPPED_MODELS_DIR
    for name in available_models(folder):
        if is_depth_card(folder / f"{name}.json"):
            return folder / f"{name}.onnx"
    return None
