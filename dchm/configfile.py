"""``--config``: one reading rule for every command that takes settings.

The value is a file (``.json``, or ``.yaml`` / ``.yml`` where PyYAML is installed) or an
inline JSON object. A value that names no file and does not start with ``{`` is taken for
a missing file, so a typo in a path says "no such file", not "Expecting value".
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["load_config_arg"]


def _yaml(text: str, where: str) -> Any:
    try:
        import yaml
    except ImportError:
        raise ValueError(f"{where}: a YAML file needs PyYAML (pip install pyyaml, or the "
                         "'service' extra); or give the settings as JSON") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{where}: not YAML ({str(exc).splitlines()[0]})") from None


def load_config_arg(value: str | None, flag: str = "--config") -> dict[str, Any]:
    """The settings a ``--config`` value gives: ``{}`` for None or an empty string.

    Raises ``ValueError`` (one line naming the flag) when the file is missing or unreadable,
    the text is not JSON / YAML, or the settings are not an object.
    """
    if value is None or not value.strip():
        return {}
    text = value.strip()
    if text.startswith("{"):
        where = f"{flag} (inline JSON)"
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not JSON ({exc.msg}, column {exc.colno})") from None
    else:
        path = Path(value).expanduser()
        where = f"{flag} {path}"
        if not path.is_file():
            raise ValueError(f"{where}: no such file (give a .json or .yaml file, or an "
                             "inline JSON object such as '{\"fusion\": {\"stride\": 3}}')")
        try:
            body = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{where}: unreadable ({exc})") from None
        if path.suffix.lower() in (".yaml", ".yml"):
            data = _yaml(body, where)
        else:
            try:
                data = json.loads(body)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{where}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object or YAML mapping of settings, got "
                         f"{type(data).__name__}")
    return data
