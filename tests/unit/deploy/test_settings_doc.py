"""docs/settings.md is generated from the settings models and must be current."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from mindcavs import stackspec
from mindcavs.cli import app
from mindcavs.commands import settings_doc

ROOT = Path(__file__).resolve().parents[3]
DOC = ROOT / "docs" / "settings.md"


def test_settings_md_is_what_the_models_say():
    assert DOC.read_text(encoding="utf-8") == settings_doc.render(), (
        "docs/settings.md is stale: run `.venv/bin/mindcavs settings-doc` from the repository root and commit it"
    )


def test_every_field_of_every_model_is_documented_with_its_default():
    text = settings_doc.render()
    for kind in stackspec.SERVICE_TYPES.values():
        model = settings_doc.load_model(kind.settings_model)
        for name, info in model.model_fields.items():
            var = f"{kind.env_prefix}{name.upper()}"
            row = next(line for line in text.splitlines() if line.startswith(f"| `{var}` |"))  # the model's table
            assert settings_doc._cell(settings_doc._env_value(info.get_default(call_default_factory=True))) in row
            assert settings_doc._cell(info.description or "") in row
    for var in stackspec.COMPOSE_VARIABLES:
        assert f"| `{var.name}` | `{var.default}` |" in text


def test_check_flag_fails_on_a_stale_file_and_passes_once_written(tmp_path):
    runner = CliRunner()
    out = tmp_path / "settings.md"
    out.write_text("# stale\n", encoding="utf-8")
    stale = runner.invoke(app, ["settings-doc", "--check", "--out", str(out)])
    assert stale.exit_code == 1
    assert runner.invoke(app, ["settings-doc", "--out", str(out)]).exit_code == 0
    assert runner.invoke(app, ["settings-doc", "--check", "--out", str(out)]).exit_code == 0
    assert out.read_text(encoding="utf-8") == settings_doc.render()


def test_a_new_field_makes_the_doc_stale(monkeypatch):
    from pydantic import Field
    from pydantic_settings import SettingsConfigDict

    base = settings_doc.load_model(stackspec.SERVICE_TYPES["mec-arbiter"].settings_model)

    class Extended(base):
        model_config = SettingsConfigDict(env_prefix="ARBITER_")
        brand_new_knob_s: float = Field(default=1.5, description="A knob added after the doc was written")

    real = settings_doc.load_model
    monkeypatch.setattr(settings_doc, "load_model",
                        lambda path: Extended if path.startswith("mec_arbiter") else real(path))
    text = settings_doc.render()
    assert "| `ARBITER_BRAND_NEW_KNOB_S` | float | `1.5` | A knob added after the doc was written |" in text
    assert text != DOC.read_text(encoding="utf-8")
