"""``--config`` reads a file (JSON or YAML) or inline JSON on every command that has one;
``dchm config`` prints the defaults; ``docs/settings.md`` is what the code generates."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dchm.cli import main
from dchm.configfile import load_config_arg

REPO = Path(__file__).resolve().parents[1]


def test_config_arg_reads_json_yaml_and_inline(tmp_path: Path) -> None:
    (tmp_path / "c.json").write_text('{"fusion": {"stride": 3}}')
    (tmp_path / "c.yaml").write_text("fusion:\n  stride: 3\n")
    want = {"fusion": {"stride": 3}}
    assert load_config_arg(str(tmp_path / "c.json")) == want
    assert load_config_arg(str(tmp_path / "c.yaml")) == want
    assert load_config_arg('{"fusion": {"stride": 3}}') == want
    assert load_config_arg(None) == {} and load_config_arg("") == {}


@pytest.mark.parametrize(("value", "needle"), [
    ("missing.json", "no such file"),
    ("{bad", "not JSON"),
    ("[1]", "no such file"),
])
def test_config_arg_errors_say_what_is_wrong(value: str, needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        load_config_arg(value)


def test_config_arg_refuses_a_list_and_bad_yaml(tmp_path: Path) -> None:
    (tmp_path / "l.json").write_text("[1, 2]")
    (tmp_path / "b.yml").write_text("a: [1,\n")
    with pytest.raises(ValueError, match="expected a JSON object or YAML mapping"):
        load_config_arg(str(tmp_path / "l.json"))
    with pytest.raises(ValueError, match="not YAML"):
        load_config_arg(str(tmp_path / "b.yml"))


def test_replay_takes_a_config_file(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """The issue's ``dchm replay --config cfg.json`` ("Expecting value" before)."""
    from dchm.simulation import SceneConfig, write_scene

    write_scene(tmp_path / "s", SceneConfig(cameras=2, people=2, frames=2, width=160,
                                            height=90, seed=3))
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"fusion": {"stride": 3}}))
    rc = main(["replay", "--dataset", str(tmp_path / "s"), "--local", "--depth", "cardboard",
               "--split", "all", "--out", str(tmp_path / "p.txt"), "--config", str(cfg),
               "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("fusion:\n  strid: 3\n")
    rc = main(["replay", "--dataset", str(tmp_path / "s"), "--local", "--depth", "cardboard",
               "--out", str(tmp_path / "p.txt"), "--config", str(bad), "--no-progress"])
    assert rc == 2 and "strid" in capsys.readouterr().err


def test_dchm_config_prints_the_defaults(capsys) -> None:  # type: ignore[no-untyped-def]
    from dchm.config import DetectorConfig

    assert main(["config"]) == 0
    assert json.loads(capsys.readouterr().out) == DetectorConfig().to_dict()
    assert main(["config", "--check", '{"matching": {"tau_vis": 0.1}}']) == 0
    assert json.loads(capsys.readouterr().out)["matching"]["tau_vis"] == 0.1
    assert main(["config", "--check", '{"fusion": {"stride": 0}}']) == 2
    assert "FusionConfig.stride" in capsys.readouterr().err
    assert main(["config", "--tracker"]) == 0
    assert json.loads(capsys.readouterr().out)["gate_m"] == 1.5
    assert main(["config", "--training", "--check", '{"gs": {"iterations": 7}}']) == 0
    assert json.loads(capsys.readouterr().out)["gs"]["iterations"] == 7


def test_settings_doc_is_the_generated_one() -> None:
    """docs/settings.md is ``dchm config --markdown``: regenerate it with
    ``dchm config --markdown > docs/settings.md`` after changing a setting."""
    pytest.importorskip("pydantic_settings")
    from dchm.config import DetectorConfig
    from dchm.settings_doc import settings_markdown

    text = settings_markdown()
    assert (REPO / "docs" / "settings.md").read_text() == text, (
        "docs/settings.md is stale: run `dchm config --markdown > docs/settings.md`")
    flat = DetectorConfig().to_dict()
    for section, fields in flat.items():
        if isinstance(fields, dict):
            for name in fields:
                assert f"`{section}.{name}`" in text
    assert "DESIGN.md" not in text and "| `" in text


def test_dchm_config_without_training_says_what_is_missing(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """The service image carries no training/: one line, exit 2, not a traceback."""
    import sys

    monkeypatch.setitem(sys.modules, "training.config", None)
    assert main(["config", "--training"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dchm config: error: needs a part that is not installed")
    assert main(["config"]) == 0  # the detector's settings need only the core


def test_run_takes_config_and_tracker_files(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    pytest.importorskip("fastapi")
    from dchm.simulation import SceneConfig, write_scene, write_videos

    site = tmp_path / "s"
    write_scene(site, SceneConfig(cameras=2, people=2, frames=3, width=160, height=90,
                                  seed=3))
    try:
        write_videos(site, fps=2.0)
    except Exception as exc:  # OpenCV without an FFV1 writer
        pytest.skip(f"no video writer here: {exc}")
    (tmp_path / "c.yaml").write_text("fusion:\n  stride: 3\n")
    (tmp_path / "t.json").write_text('{"gate_m": 1.0}')
    args = ["run", "--dataset", str(site), "--video", f"C1={site / 'videos' / 'C1.mkv'}",
            "--video", f"C2={site / 'videos' / 'C2.mkv'}", "--depth", "cardboard",
            "--out", str(tmp_path / "p.txt"), "--max-frame-sets", "2"]
    assert main([*args, "--config", str(tmp_path / "c.yaml"),
                 "--tracker", str(tmp_path / "t.json")]) == 0, capsys.readouterr().err
    assert main([*args, "--tracker", str(tmp_path / "none.json")]) == 2
    assert "--tracker" in capsys.readouterr().err
