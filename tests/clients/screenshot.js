// Open a bundlebody page in headless Chromium (the system one, driven by playwright-core) with every
// request that is not the page itself refused and recorded, wait until it is ready, take a screenshot.
//
// usage: node screenshot.js PAGE.html OUT.png OPTIONS_JSON
//   OPTIONS_JSON: {"width": 1200, "height": 800, "wait": "viewer" | "load", "full_page": false,
//                  "frame": 60, "view": "camera" | "reset", "hide": ["skeleton", "grid", "camera", "mesh"],
//                  "hide_ui": false, "play_ms": 0}
//   hide_ui: no panel, timeline or status box over the 3D view; play_ms: first press play (the button), wait
//   that long, pause, and report the frames played in that page time (viewer.played); then frame / view / hide.
//   "viewer" waits for window.bundlebodyViewer.ready (or its error); frame / view / hide drive its API.
// Prints one JSON line: {requests_blocked, console_errors, page_errors, viewer, images, webgl, size}.
// Environment: CHROMIUM (default /usr/bin/chromium); NODE_PATH must reach playwright-core.
'use strict';
const path = require('path');
const { chromium } = require('playwright-core');

(async () => {
  const [pagePath, out, optionsText] = process.argv.slice(2);
  const o = Object.assign({ width: 1200, height: 800, wait: 'load', full_page: false, hide: [] }, JSON.parse(optionsText || '{}'));
  const url = 'file://' + path.resolve(pagePath);
  const browser = await chromium.launch({
    executablePath: process.env.CHROMIUM || '/usr/bin/chromium',
    headless: true,
    // WebGL without a GPU: ANGLE on SwiftShader (software), which Chromium only allows when asked to.
    args: ['--no-sandbox', '--disable-gpu', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
           '--disable-background-networking', '--disable-component-update', '--disable-sync', '--no-first-run'],
  });
  const result = { requests_blocked: [], console_errors: [], page_errors: [], viewer: null, images: null, webgl: null, size: null };
  try {
    const context = await browser.newContext({ viewport: { width: o.width, height: o.height }, deviceScaleFactor: 1 });
    await context.route('**/*', (route) => {
      const u = route.request().url();
      if (u === url || u.startsWith('data:') || u.startsWith('blob:')) return route.continue();
      result.requests_blocked.push(u);
      return route.abort();
    });
    const page = await context.newPage();
    page.on('console', (m) => { if (m.type() === 'error') result.console_errors.push(m.text()); });
    page.on('pageerror', (e) => result.page_errors.push(String(e)));
    await page.goto(url, { waitUntil: 'load', timeout: 90000 });
    result.webgl = await page.evaluate(() => {
      const gl = document.createElement('canvas').getContext('webgl2');
      if (!gl) return null;
      const ext = gl.getExtension('WEBGL_debug_renderer_info');
      return ext ? gl.getParameter(ext.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);
    });
    if (o.wait === 'viewer') {
      await page.waitForFunction(() => window.bundlebodyViewer && (window.bundlebodyViewer.ready || window.bundlebodyViewer.error),
        null, { timeout: 90000 });
      let played = null;
      if (o.play_ms && await page.evaluate(() => window.bundlebodyViewer.ready)) {
        const now = () => page.evaluate(() => [performance.now(), window.bundlebodyViewer.frame()]);
        await page.click('#play');
        const start = await now();
        await page.waitForTimeout(o.play_ms);
        const end = await now();
        await page.click('#play');
        played = { frames: end[1] - start[1], seconds: (end[0] - start[0]) / 1000 };
      }
      await page.evaluate((opts) => {
        const v = window.bundlebodyViewer;
        if (!v.ready) return;
        (opts.hide || []).forEach((what) => v.show(what, false));
        if (opts.view === 'camera') v.cameraView();
        if (opts.view === 'reset') v.resetView();
        if (opts.frame !== undefined) v.setFrame(opts.frame);
        if (opts.hide_ui) ['panel', 'bar', 'status'].forEach((id) => { document.getElementById(id).style.display = 'none'; });
      }, o);
      result.viewer = await page.evaluate(() => {
        const v = window.bundlebodyViewer;
        return { ready: v.ready, error: v.error, frameCount: v.frameCount, tracks: v.tracks, frame: v.frame() };
      });
      result.viewer.played = played;
    }
    result.images = await page.evaluate(() => Array.from(document.images).map((im) => ({
      alt: im.alt, complete: im.complete, width: im.naturalWidth, height: im.naturalHeight })));
    result.size = await page.evaluate(() => [document.documentElement.scrollWidth, document.documentElement.scrollHeight]);
    await page.screenshot({ path: out, fullPage: !!o.full_page });
  } finally {
    await browser.close();
  }
  process.stdout.write(JSON.stringify(result) + '\n');
})().catch((e) => { process.stderr.write('screenshot failed: ' + (e && e.stack || e) + '\n'); process.exit(3); });
