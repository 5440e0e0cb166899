"""The browser tests' guard: a missing chromium skips them on a developer's machine and
fails them in CI (a skip is not a pass)."""

import pytest

from tests.harness import browser


@pytest.fixture
def no_chromium(monkeypatch):
    monkeypatch.setattr(browser.shutil, "which", lambda name: None)


def test_without_chromium_the_test_fails_under_ci(no_chromium, monkeypatch):
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="no chromium on PATH .*under CI=true"):
        browser.chromium_path()


def test_without_chromium_a_developer_sees_a_skip_with_its_reason(no_chromium, monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no chromium on PATH"):
        browser.chromium_path()
