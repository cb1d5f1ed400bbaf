"""``dchm config``: print every setting's default, or check a file of overrides."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

HELP = ("print the detector's settings with their defaults as JSON (--tracker, --training: "
        "those settings; --markdown: the settings reference); --check FILE: validate "
        "overrides and print the settings they give")


def add_arguments(p: argparse.ArgumentParser) -> None:
    what = p.add_mutually_exclusive_group()
    what.add_argument("--tracker", action="store_true", help="TrackerConfig (dchm run --tracker)")
    what.add_argument("--training", action="store_true", help="TrainConfig (dchm train --config)")
    what.add_argument("--markdown", action="store_true",
                      help="the settings reference, docs/settings.md, as Markdown")
    p.add_argument("--check", metavar="FILE|JSON", default=None,
                   help="overrides (.json / .yaml file or inline JSON) to validate; prints "
                        "the full settings they give, exit 2 with the field named when wrong")


def _dump(obj: object) -> str:
    from dchm.settings_doc import json_default

    return json.dumps(dataclasses.asdict(obj), indent=1, default=json_default)  # type: ignore[arg-type]


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except ImportError as exc:  # the service image has no training/, the core no pydantic
        raise ValueError(f"needs a part that is not installed ({exc}); install the matching "
                         "extra, e.g. pip install '.[service,training]'") from None


def _run(args: argparse.Namespace) -> int:
    from dchm.configfile import load_config_arg

    if args.markdown:
        if args.check:
            raise ValueError("--check: not with --markdown")
        from dchm.settings_doc import settings_markdown

        sys.stdout.write(settings_markdown())
        return 0
    overrides = load_config_arg(args.check, "--check")
    if args.tracker:
        from dchm.tracking import TrackerConfig

        names = {f.name for f in dataclasses.fields(TrackerConfig)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"TrackerConfig: unknown field(s) {bad}")
        print(_dump(TrackerConfig(**overrides)))
    elif args.training:
        from training.config import train_config_from_dict

        print(_dump(train_config_from_dict(overrides, where="--check")))
    else:
        from dchm.config import DetectorConfig

        print(json.dumps(DetectorConfig.from_dict(overrides).to_dict(), indent=1))
    return 0
