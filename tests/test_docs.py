"""The docs stay true to the code: the settings reference is the generated page."""

from __future__ import annotations

from control import settings_doc


def test_the_settings_reference_is_the_generated_page():
    # docs/settings.md is rendered from the settings' descriptions; after adding or changing a setting, regenerate it
    assert settings_doc.PAGE.read_text() == settings_doc.render(), (
        f"docs/settings.md is not current: run `{settings_doc.REGENERATE}`"
    )
