#!/usr/bin/env python3
"""Screenshot of a running skelgs studio for the docs: picks a joint, turns it with the X
slider, and saves the page as a PNG. Needs Debian's chromium + chromium-driver and
`pip install selenium`.

    skelgs studio ASSET --dataset DATASET --port 7860 &
    python3 tools/studio_screenshot.py http://127.0.0.1:7860/ docs/studio.png --joint joint_3
"""
import argparse
import tempfile
import time

from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.action_chains import ActionChains
from selenium.webdriver.common.by import By


def wait(driver, script, what, timeout=30):
    start = time.time()
    while not driver.execute_script(script):
        if time.time() - start > timeout:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.05)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("url")
    ap.add_argument("out")
    ap.add_argument("--joint", help="joint to pick (default: none)")
    ap.add_argument("--degrees", type=float, default=40.0, help="X slider change")
    ap.add_argument("--size", default="1400,800")
    args = ap.parse_args()
    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for flag in ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-dev-shm-usage", f"--window-size={args.size}",
                 "--force-device-scale-factor=1",
                 f"--user-data-dir={tempfile.mkdtemp(prefix='studio-shot-')}"]:
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
    try:
        driver.get(args.url)
        wait(driver, "return !!window.studio && window.studio.framesReceived > 0", "the first frame")
        if args.joint:
            span = driver.find_element(By.XPATH, f"//ul[@id='tree']//span[text()='{args.joint}']")
            span.click()
            wait(driver, f"return document.getElementById('joint-name').textContent === '{args.joint}'", "the pick")
            slider = driver.find_element(By.ID, "rx")
            px = slider.size["width"] * args.degrees / 360.0
            # Press where the slider's value is now, then drag by the change.
            value = float(slider.get_attribute("value"))
            x0 = slider.size["width"] * (value + 180.0) / 360.0 - slider.size["width"] / 2
            ActionChains(driver).move_to_element_with_offset(slider, int(x0), 0).click_and_hold() \
                .move_by_offset(int(px), 0).release().perform()
            wait(driver, "return window.studio.state.edits.length >= 1", "the edit")
        time.sleep(1.0)
        driver.save_screenshot(args.out)
        print(f"wrote {args.out}")
    finally:
        driver.quit()


if __name__ == "__main__":
    main()
