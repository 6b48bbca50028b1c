"""The page of flame serve in a real browser: Debian's chromium and chromium-driver driven by
selenium, headless.  Pick a preset, move a knob, submit through the form, watch the
progress bar and wait for the preview.

Skipped when chromium, chromium-driver or selenium is missing, except with
FLAMECLI_REQUIRE_BROWSER=1 (set by .ci/run), where that is a failure.
FLAMECLI_SCREENSHOT=FILE also saves the page, finished, as a PNG (docs/images/serve_page.png)."""
import os
import shutil
import tempfile

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("uvicorn")

from flamecli.serve.process import ServerProcess  # noqa: E402

REQUIRED = os.environ.get("FLAMECLI_REQUIRE_BROWSER") == "1"


def _browser():
    missing = []
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip install 'flamecli[dev]')")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if chromium is None:
        missing.append("chromium (apt-get install chromium)")
    if driver is None:
        missing.append("chromedriver (apt-get install chromium-driver)")
    if missing:
        message = "the page test needs " + ", ".join(missing)
        if REQUIRED:
            pytest.fail(message + " (FLAMECLI_REQUIRE_BROWSER=1)")
        pytest.skip(message)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="flame-chromium-")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--no-first-run", f"--user-data-dir={profile}", "--window-size=900,1100"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=options), profile


def test_the_page_submits_a_render_and_shows_its_preview(tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.select import Select
    from selenium.webdriver.support.ui import WebDriverWait

    browser, profile = _browser()
    server = ServerProcess(tmp_path / "data", workers=1, extra=("--threads-per-job", "1", "--job-nice", "0"),
                           log=tmp_path / "server.log").start()
    try:
        browser.get(f"http://127.0.0.1:{server.port}/")
        wait = WebDriverWait(browser, 30)
        wait.until(lambda b: len(Select(b.find_element(By.ID, "preset")).options) > 1)
        Select(browser.find_element(By.ID, "preset")).select_by_value("default")
        # move the height knob as a user would (the range input, by keys)
        height = browser.find_element(By.ID, "knob-height")
        for _ in range(4):
            height.send_keys("\ue014")  # ARROW_RIGHT: +0.05 each
        assert browser.find_element(By.CSS_SELECTOR, "output[for=knob-height]").text == "0.70"
        for field, value in (("duration", "0.1"), ("size", "32x48"), ("preroll", "0.05")):
            element = browser.find_element(By.ID, field)
            element.clear()
            element.send_keys(value)
        Select(browser.find_element(By.ID, "renderer")).select_by_value("raymarch")
        browser.find_element(By.ID, "submit").click()

        WebDriverWait(browser, 240).until(
            lambda b: b.find_element(By.ID, "job-state").text in ("done", "failed", "cancelled")
            or b.find_element(By.ID, "error").is_displayed())
        assert browser.find_element(By.ID, "job-state").text == "done", browser.find_element(By.ID, "error").text
        preview = WebDriverWait(browser, 30).until(ec.visibility_of_element_located((By.ID, "preview")))
        WebDriverWait(browser, 30).until(lambda b: b.execute_script(
            "return arguments[0].complete && arguments[0].naturalWidth > 0", preview))
        assert browser.execute_script("return arguments[0].naturalWidth", preview) == 32
        bar = browser.find_element(By.ID, "progress")
        assert bar.get_attribute("value") == bar.get_attribute("max") == "3"
        assert browser.find_element(By.ID, "download").get_attribute("href").endswith("/zip")
        job_id = browser.find_element(By.ID, "job-id").text
        manifest = server.call("GET", f"/jobs/{job_id}/manifest")[1]
        assert manifest["scene"]["knobs"]["height"] == pytest.approx(0.7)
        browser.save_screenshot(str(tmp_path / "serve_page.png"))
        if os.environ.get("FLAMECLI_SCREENSHOT"):
            browser.save_screenshot(os.environ["FLAMECLI_SCREENSHOT"])
    finally:
        browser.quit()
        server.stop()
        shutil.rmtree(profile, ignore_errors=True)
