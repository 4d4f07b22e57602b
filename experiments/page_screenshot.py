"""A screenshot of an episode page (experiments.episode_pages) taken offline in headless
Chromium: the page's CDN scripts (three.js, lil-gui, pako, es-module-shims, brax's viewer) are
served from a local copy, the npm packages under ASSETS/node_modules and brax's viewer from the
installed brax package.

    apt-get install -y chromium
    (cd ASSETS && npm install three@0.150.1 lil-gui@0.18.0 pako@2.1.0 es-module-shims@1.6.3)
    python -m experiments.page_screenshot PAGE.html OUT.png --assets ASSETS
"""
from __future__ import annotations

import argparse
import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
from typing import Dict, Tuple

# CDN addresses in brax's page template -> (npm package, version, file in the package); the
# viewer's own script comes from brax's package.
UNPKG = re.compile(r"https://unpkg\.com/(?P<pkg>[\w.-]+)@(?P<ver>[\w.-]+)/(?P<file>[^\"']*)")
JSDELIVR_NPM = re.compile(r"https://cdn\.jsdelivr\.net/npm/(?P<pkg>[\w.-]+)@(?P<ver>[\w.-]+)"
                          r"/\+esm")
BRAX_VIEWER = re.compile(r"https://cdn\.jsdelivr\.net/gh/google/brax@v[\w.-]+/brax/visualizer/"
                         r"js/")


def local_page(page: str, assets: str) -> str:
    """`page` with every CDN address rewritten to the local server's paths (/node_modules/...,
    /viewer/...); ValueError if a package is missing from ASSETS/node_modules, has another
    version than the page asks for, or an address is of no known CDN."""
    def package(pkg: str, ver: str) -> Tuple[str, dict]:
        """The package's server path and its package.json."""
        meta = os.path.join(assets, "node_modules", pkg, "package.json")
        if not os.path.exists(meta):
            raise ValueError(f"{pkg}@{ver} is not installed under {assets}/node_modules "
                             f"(npm install {pkg}@{ver})")
        have = json.load(open(meta))
        if have["version"] != ver:
            raise ValueError(f"the page asks for {pkg}@{ver}; {assets} has {have['version']}")
        return f"/node_modules/{pkg}", have

    def esm_entry(match) -> str:
        root, have = package(match["pkg"], match["ver"])
        return f"{root}/{have.get('module') or have['main']}"

    page = UNPKG.sub(lambda m: f"{package(m['pkg'], m['ver'])[0]}/{m['file']}", page)
    page = JSDELIVR_NPM.sub(esm_entry, page)
    page = BRAX_VIEWER.sub("/viewer/", page)
    left = re.findall(r"https?://[^\"'\s]+", page)
    if left:
        raise ValueError(f"no local copy for {left[0]}")
    return page


def _serve(directory: str) -> http.server.ThreadingHTTPServer:
    handler = functools.partial(_QuietHandler, directory=directory)
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def screenshot(page_path: str, out: str, assets: str, chromium: str, size: Dict[str, int],
               wait_ms: int) -> None:
    """Serves the rewritten page with its assets on localhost and has headless Chromium draw
    it for `wait_ms` of virtual time (WebGL through SwiftShader, no GPU) into `out`."""
    import brax
    from metadt_jax.core.io import atomic_path
    with tempfile.TemporaryDirectory() as site:
        with open(os.path.join(site, "page.html"), "w") as f:
            f.write(local_page(open(page_path).read(), assets))
        os.symlink(os.path.abspath(os.path.join(assets, "node_modules")),
                   os.path.join(site, "node_modules"))
        shutil.copytree(os.path.join(os.path.dirname(brax.__file__), "visualizer", "js"),
                        os.path.join(site, "viewer"))
        server = _serve(site)
        shot = os.path.join(site, "shot.png")
        try:
            done = subprocess.run(
                [chromium, "--headless", "--no-sandbox", "--hide-scrollbars",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", f"--virtual-time-budget={wait_ms}",
                 f"--window-size={size['width']},{size['height']}", f"--screenshot={shot}",
                 f"http://127.0.0.1:{server.server_address[1]}/page.html"],
                capture_output=True, text=True, timeout=300)
        finally:
            server.shutdown()
        if done.returncode != 0 or not os.path.exists(shot):
            last = (done.stderr.strip().splitlines() or ["no message"])[-1]
            raise OSError(f"{chromium} made no screenshot: {last}")
        with atomic_path(out) as tmp:
            shutil.copyfile(shot, tmp)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("page", help="an episode page, DIR/pages/<run>-task<id>.html")
    p.add_argument("out", help="the PNG to write")
    p.add_argument("--assets", required=True,
                   help="a folder whose node_modules holds the page's npm packages")
    p.add_argument("--chromium", default="/usr/bin/chromium")
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    p.add_argument("--wait-ms", type=int, default=5000,
                   help="virtual time the page runs before the shot")
    args = p.parse_args(argv)
    from metadt_jax.core.errors import USER_ERRORS
    try:
        screenshot(args.page, args.out, args.assets, args.chromium,
                   {"width": args.width, "height": args.height}, args.wait_ms)
    except (OSError, ValueError, subprocess.TimeoutExpired, *USER_ERRORS) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
