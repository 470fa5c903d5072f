// Drives the /ui/ page in the system chromium (headless, software WebGL) for
// tests/ui_browser.rs, which starts the real server and checks what this
// script reports. Prints one JSON object on stdout; screenshots go to OUT.
//
//   node ui/test/browser.mjs flow BASE OUT CTA SPECT METHOD DEFECT_X DEFECT_Y DEFECT_Z
//   node ui/test/browser.mjs auth BASE OUT
//
// CHROMIUM names the browser binary (default /usr/bin/chromium).

import puppeteer from "puppeteer-core";
import { writeFileSync } from "node:fs";
import { join } from "node:path";

const [mode, base, out, ...rest] = process.argv.slice(2);
const report = { mode, console: [], pageErrors: [], foreignRequests: [], failedRequests: [] };

const browser = await puppeteer.launch({
  executablePath: process.env.CHROMIUM || "/usr/bin/chromium",
  headless: true,
  args: [
    "--no-sandbox", // CI runs as root
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--ignore-gpu-blocklist",
    "--window-size=1280,800",
    "--disable-dev-shm-usage",
  ],
  protocolTimeout: 900_000,
});

function done(code = 0) {
  process.stdout.write(JSON.stringify(report) + "\n");
  return browser.close().then(() => process.exit(code));
}

try {
  const page = await browser.newPage();
  await page.setViewport({ width: 1280, height: 800, deviceScaleFactor: 1 });
  const origin = new URL(base).origin;
  page.on("console", (m) => report.console.push(`${m.type()}: ${m.text()}`));
  page.on("pageerror", (e) => report.pageErrors.push(String(e)));
  page.on("request", (r) => {
    const u = r.url();
    if (!u.startsWith(origin) && !u.startsWith("data:") && !u.startsWith("blob:")) report.foreignRequests.push(u);
  });
  page.on("requestfailed", (r) => {
    const why = r.failure() && r.failure().errorText;
    // an SSE stream the page aborts on navigation is not a failure
    if (why !== "net::ERR_ABORTED") report.failedRequests.push(`${r.url()} ${why}`);
  });
  if (mode === "flow") await flow(page, rest);
  else if (mode === "auth") await auth(page);
  else throw new Error(`unknown mode ${mode}`);
  await done(0);
} catch (error) {
  report.fatal = String(error && error.stack ? error.stack : error);
  await done(1);
}

async function flow(page, [cta, spect, method, dx, dy, dz]) {
  const defect = [Number(dx), Number(dy), Number(dz)];
  await page.goto(`${base}/ui/`, { waitUntil: "load" });
  await page.waitForFunction(() => window.cardiofuse && window.cardiofuse.listLoaded, { timeout: 60_000 });
  report.title = await page.title();
  await (await page.$("#cta-file")).uploadFile(cta);
  await (await page.$("#spect-file")).uploadFile(spect);
  await page.select("#method", method);
  // keyboard only: focus the button and press Enter
  await page.focus("#submit-job");
  await page.keyboard.press("Enter");
  await page.waitForSelector("#submit-status[data-job-id]", { timeout: 300_000 });
  const jobId = await page.$eval("#submit-status", (e) => e.dataset.jobId);
  report.jobId = jobId;
  // follow the row the SSE stream updates: record every state and progress seen
  report.rowStates = await page.evaluate(
    (id) =>
      new Promise((resolve) => {
        const seen = [];
        const look = () => {
          const row = document.getElementById(`job-${id}`);
          if (row) {
            const state = row.children[2].textContent;
            const progress = Number(row.children[3].querySelector("progress").value);
            const last = seen[seen.length - 1];
            if (!last || last.state !== state || last.progress !== progress) seen.push({ state, progress });
            if (["succeeded", "failed", "cancelled"].includes(state)) return resolve(seen);
          }
          setTimeout(look, 100);
        };
        look();
      }),
    jobId,
  );
  report.sseStreams = await page.evaluate(() => performance.getEntriesByType("resource").filter((e) => e.name.includes("/events")).length);

  await page.goto(`${base}/ui/jobs/${jobId}`, { waitUntil: "load" });
  await page.waitForFunction(() => ["ready", "error"].includes(document.getElementById("viewer-status").dataset.state), { timeout: 300_000 });
  report.viewer = await page.$eval("#viewer-status", (e) => ({ ...e.dataset, text: e.textContent }));
  report.status = await page.evaluate(() => ({
    volumes: window.cardiofuse.viewer.volumes,
    meshes: window.cardiofuse.viewer.meshes,
    nvVolumes: window.cardiofuse.viewerObject ? window.cardiofuse.viewerObject.nv.volumes.length : 0,
    nvMeshes: window.cardiofuse.viewerObject ? window.cardiofuse.viewerObject.nv.meshes.length : 0,
    glError: window.cardiofuse.viewerObject ? window.cardiofuse.viewerObject.nv.gl.getError() : -1,
  }));
  if (report.viewer.state !== "ready") return;
  report.segments = await page.$$eval("#polar .segment", (s) => s.map((e) => e.dataset.segment));
  report.territoryRows = await page.$$eval("#territories tbody tr", (rows) => rows.map((r) => r.textContent));
  report.metricsRows = await page.$$eval("#metrics tbody tr", (rows) => rows.length);
  report.timingRows = await page.$$eval("#timings tbody tr", (rows) => rows.map((r) => r.children[0].textContent));
  report.downloads = await page.$$eval("#downloads a", (a) => a.map((e) => e.textContent));
  report.qa = await page.$eval("#qa-flag", (e) => e.textContent);

  // the documentation screenshot: the page as a person first sees it
  await page.screenshot({ path: join(out, "job_page.png") });

  // crosshair to the defect through the form (type the LPS coordinates, press Go)
  for (const [id, v] of [["#cx", defect[0]], ["#cy", defect[1]], ["#cz", defect[2]]]) {
    await page.$eval(id, (e) => (e.value = ""));
    await page.type(id, v.toFixed(1));
  }
  await page.click("#viewer-controls button[type=submit]");
  report.crosshair = await page.evaluate(() => window.cardiofuse.viewerObject.crosshairLps());
  const canvasBox = await (await page.$("#viewer")).boundingBox();
  report.canvas = { width: canvasBox.width, height: canvasBox.height };
  // a pixel 3 px diagonally off the crosshair centre (the crosshair lines are
  // horizontal/vertical), in the element screenshot's frame (+ the 1 px border)
  report.defectPixel = await page.evaluate((p) => {
    const px = window.cardiofuse.viewerObject.pixelOf(p, 0);
    const border = parseFloat(getComputedStyle(document.getElementById("viewer")).borderLeftWidth);
    return px && [Math.round(px[0] + border) + 3, Math.round(px[1] + border) + 3];
  }, defect);
  report.spectAtDefect = await page.evaluate((p) => window.cardiofuse.viewerObject.spectAt(p), defect);

  const setRange = (id, value) =>
    page.$eval(id, (e, v) => {
      e.value = String(v);
      e.dispatchEvent(new Event("input"));
    }, value);
  const shot = async (name) => {
    await page.evaluate(() => window.cardiofuse.viewerObject.nv.drawScene());
    await new Promise((r) => setTimeout(r, 300));
    await (await page.$("#viewer")).screenshot({ path: join(out, name) });
  };
  // the overlay pair without the point layers, so that no surface point can sit on the pixel
  const toggleMeshes = async () => {
    for (const box of await page.$$("[data-mesh]")) await box.click();
  };
  await toggleMeshes();
  await setRange("#threshold", 0);
  await page.select("#colormap", "warm");
  await setRange("#opacity", 100);
  await shot("overlay.png");
  await setRange("#opacity", 0);
  await shot("no_overlay.png");
  await setRange("#opacity", 60);
  await setRange("#threshold", 30);
  await shot("no_surfaces.png");
  await toggleMeshes();
  await shot("surfaces.png");
  report.meshesShown = await page.$$eval("[data-mesh]", (b) => b.map((e) => e.checked));

  // polar map: keyboard to segment 7 (Tab to it, Enter) and read where the crosshair went
  await page.$eval('#polar .segment[data-segment="7"]', (e) => e.focus());
  await page.keyboard.press("Enter");
  report.segmentPick = await page.evaluate(() => ({
    selected: window.cardiofuse.selectedSegment,
    crosshair: window.cardiofuse.viewerObject.crosshairLps(),
    inputs: ["cx", "cy", "cz"].map((id) => Number(document.getElementById(id).value)),
  }));
  await page.click('#polar .segment[data-segment="17"]');
  report.segmentPick17 = await page.evaluate(() => window.cardiofuse.selectedSegment);
}

async function auth(page) {
  const message = async () => {
    await page.waitForFunction(() => window.cardiofuse && window.cardiofuse.loaded, { timeout: 30_000 });
    return page.$eval("#message", (e) => ({ hidden: e.hidden, text: e.textContent }));
  };
  await page.goto(`${base}/ui/`, { waitUntil: "load" });
  report.noToken = await message();
  // the token form, by keyboard
  await page.focus("#token");
  await page.keyboard.type("wrong-token");
  await page.keyboard.press("Enter");
  report.wrongToken = await message();
  await page.$eval("#token", (e) => (e.value = ""));
  await page.type("#token", "reader-token");
  await page.click("#token-form button[type=submit]");
  report.forbidden = await message();
  report.stored = await page.evaluate(() => sessionStorage.getItem("cardiofuse.token"));
  await page.goto(`${base}/ui/jobs/0190a3a0-0000-7000-8000-000000000000`, { waitUntil: "load" });
  report.jobPageForbidden = await message();
  writeFileSync(join(out, "auth.txt"), JSON.stringify(report.forbidden));
}
