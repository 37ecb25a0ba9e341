"""Whether the browser tests can run here, and what to do when they cannot."""

import os
import shutil

import pytest


def browser_missing() -> str | None:
    if not os.path.exists("/usr/bin/chromium"):
        return "Debian chromium not installed (/usr/bin/chromium)"
    try:
        import playwright  # noqa: F401
    except ImportError:
        return "playwright (python package) not installed"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare/ip not available"
    return None


def require_browser() -> None:
    """Skip without a browser, except under HIL_REQUIRE_BROWSER=1 (CI), where that is a failure."""
    reason = browser_missing()
    if reason:
        if os.environ.get("HIL_REQUIRE_BROWSER") == "1":
            pytest.fail(f"HIL_REQUIRE_BROWSER=1 but {reason}")
        pytest.skip(reason)
