//! The web page in a real browser: `panoloc serve` over a gallery of the geovisio panoramas (the
//! API tests' `common::server`), headless Chromium driven through chromedriver by `fantoccini`.
//!
//! Needs Debian's `chromium` and `chromium-driver` (or `PANOLOC_CHROMEDRIVER` / `PANOLOC_CHROMIUM`),
//! so it is `#[ignore]`d: a plain `cargo test` lists it as ignored rather than reporting a pass for
//! a test that did not run. Run it with `cargo test --test browser -- --ignored` (`.ci/run` does).
//! Asked for without a browser, it fails with the install command.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::server::Server;
use fantoccini::{Client, ClientBuilder, Locator};
use panoloc::encoder::preprocess;
use panoloc::eval::queries::{QueryParams, render_query};
use serde_json::{Value, json};

/// The panorama the query photo is rendered from, and the yaw it looks at. Yaw 345° is near the
/// seam, so the best window (16 windows of 60°: window 14 spans 315°..375°) wraps around it. The
/// five panoramas are metres apart; this view wins with the widest margin over its neighbours
/// (cosine 0.911 against 0.862 for the runner-up with the default encoder).
const QUERY_PANORAMA: usize = 4;
const QUERY_YAW_DEG: f64 = 345.0;
/// This panorama is indexed without a heading, so the page must show it as unknown.
const NO_HEADING_PANORAMA: usize = 5;

fn external_id(i: usize) -> String {
    format!("geovisio-{i}")
}

/// chromedriver and the Chromium binary; panics with the install command when either is missing
/// (the test only runs when asked for, so a missing browser is a failure, never a silent pass).
fn browser_programs() -> (PathBuf, Option<PathBuf>) {
    let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    let driver = match env("PANOLOC_CHROMEDRIVER") {
        Some(p) => Some(PathBuf::from(p)).filter(|p| p.is_file()),
        None => find_program(&["/usr/bin/chromedriver", "chromedriver"]),
    };
    let chromium = match env("PANOLOC_CHROMIUM") {
        Some(p) => Some(PathBuf::from(p)).filter(|p| p.is_file()),
        None => find_program(&["/usr/bin/chromium", "chromium", "chromium-browser", "google-chrome"]),
    };
    match (driver, &chromium) {
        (Some(driver), Some(_)) => (driver, chromium),
        (driver, _) => {
            let missing = if driver.is_none() { "chromedriver" } else { "chromium" };
            panic!(
                "{missing} not found: install it with `sudo apt-get install chromium chromium-driver` \
                 (or set PANOLOC_CHROMEDRIVER / PANOLOC_CHROMIUM), or leave out `--ignored`"
            );
        }
    }
}

/// The first of `candidates` (absolute paths or names on `PATH`) that is a file.
fn find_program(candidates: &[&str]) -> Option<PathBuf> {
    candidates.iter().find_map(|c| {
        let p = Path::new(c);
        if p.is_absolute() {
            return Some(p.to_path_buf()).filter(|p| p.is_file());
        }
        std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()).map(|d| d.join(c)).find(|p| p.is_file())
    })
}

/// A running `chromedriver` on a loopback port, killed (and reaped) when dropped.
struct Chromedriver {
    url: String,
    child: Child,
}

impl Chromedriver {
    /// Starts `program` and waits until its `/status` says it is ready. `log` receives its output.
    fn start(program: &Path, log: &Path) -> anyhow::Result<Self> {
        let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
        let log_file = std::fs::File::create(log)?;
        let child = Command::new(program)
            .arg(format!("--port={port}"))
            .arg("--allowed-ips=127.0.0.1")
            .stdin(Stdio::null())
            .stdout(log_file.try_clone()?)
            .stderr(log_file)
            .spawn()
            .map_err(|e| anyhow::anyhow!("starting {}: {e}", program.display()))?;
        let mut driver = Self { url: format!("http://127.0.0.1:{port}"), child };
        let http: ureq::Agent =
            ureq::Agent::config_builder().proxy(None).timeout_global(Some(Duration::from_secs(5))).build().into();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(status) = driver.child.try_wait()? {
                anyhow::bail!(
                    "chromedriver exited with {status}: {}",
                    std::fs::read_to_string(log).unwrap_or_default()
                );
            }
            if let Ok(mut response) = http.get(format!("{}/status", driver.url)).call()
                && let Ok(text) = response.body_mut().read_to_string()
                && serde_json::from_str::<Value>(&text).is_ok_and(|v| v["value"]["ready"] == true)
            {
                return Ok(driver);
            }
            anyhow::ensure!(Instant::now() < deadline, "chromedriver did not become ready in 30 s");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// A headless Chromium session (`binary`, if given) with a `width` x `height` window.
    async fn session(&self, binary: Option<&Path>, width: u32, height: u32) -> anyhow::Result<Client> {
        let mut options = json!({
            "args": [
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-extensions",
                "--no-proxy-server",
                "--hide-scrollbars",
                format!("--window-size={width},{height}"),
            ]
        });
        if let Some(binary) = binary {
            options["binary"] = json!(binary.display().to_string());
        }
        let mut caps = serde_json::Map::new();
        caps.insert("browserName".into(), json!("chrome"));
        caps.insert("goog:chromeOptions".into(), options);
        // chromedriver is on loopback: plain HTTP, no TLS connector.
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        Ok(ClientBuilder::new(connector).capabilities(caps).connect(&self.url).await?)
    }
}

impl Drop for Chromedriver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Polls `script` until it returns something other than null/false, or fails after `timeout`.
async fn wait_for(browser: &Client, what: &str, timeout: Duration, script: &str) -> anyhow::Result<Value> {
    let deadline = Instant::now() + timeout;
    loop {
        let v = browser.execute(script, vec![]).await?;
        if !(v.is_null() || v == false) {
            return Ok(v);
        }
        anyhow::ensure!(Instant::now() < deadline, "timed out after {timeout:?} waiting for {what}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn css(selector: &str) -> Locator<'_> {
    Locator::Css(selector)
}

/// Indexes the five geovisio panoramas through a manifest, so each has a known external id.
/// Returns the gallery and the position of the query's panorama.
fn build_gallery(dir: &Path) -> (PathBuf, (f64, f64)) {
    let sources = panoloc::indexer::sources::discover(&common::geovisio_panoramas(), None).unwrap();
    assert_eq!(sources.len(), 5);
    let mut csv = String::from("file,lat,lon,heading_deg,external_id\n");
    let mut query_position = None;
    for (i, s) in sources.iter().enumerate() {
        let n: usize = s.path.file_stem().unwrap().to_str().unwrap().parse().unwrap();
        assert_eq!(n, i + 1, "geovisio panoramas in order");
        let (lat, lon) = s.meta.position.expect("geovisio panoramas have GPS");
        if n == QUERY_PANORAMA {
            query_position = Some((lat, lon));
        }
        let heading = if n == NO_HEADING_PANORAMA {
            String::new()
        } else {
            s.meta.heading_deg.expect("geovisio panoramas have a heading").to_string()
        };
        csv += &format!("{},{lat},{lon},{heading},{}\n", s.path.display(), external_id(n));
    }
    let manifest = dir.join("manifest.csv");
    std::fs::write(&manifest, csv).unwrap();
    let gallery = dir.join("gallery");
    let out = Command::new(env!("CARGO_BIN_EXE_panoloc"))
        .arg("index")
        .arg("--gallery")
        .arg(&gallery)
        .arg(&manifest)
        .output()
        .unwrap();
    assert!(out.status.success(), "index failed: {}", String::from_utf8_lossy(&out.stderr));
    (gallery, query_position.unwrap())
}

/// A phone-like photo rendered from one panorama, level, with mild photometric changes.
fn render_photo(path: &Path) {
    let pano =
        preprocess::open_image(&common::geovisio(&format!("{QUERY_PANORAMA}.jpg")), preprocess::DEFAULT_MAX_PIXELS)
            .unwrap();
    let q = QueryParams {
        yaw_deg: QUERY_YAW_DEG,
        pitch_deg: 2.0,
        roll_deg: 1.0,
        hfov_deg: 65.0,
        width: 768,
        height: 1024,
        brightness: 1.05,
        contrast: 0.95,
        saturation: 1.0,
        hue: 0.0,
        gamma: 1.0,
        blur_sigma: 0.0,
        noise_sigma: 1.0,
        jpeg_quality: 85,
        noise_seed: 7,
    };
    std::fs::write(path, render_query(&pano, &q).unwrap()).unwrap();
}

#[test]
#[ignore = "needs chromium and chromium-driver (apt-get install chromium chromium-driver); run with `cargo test --test browser -- --ignored`"]
fn the_page_localizes_an_uploaded_photo() {
    let (driver_bin, chromium) = browser_programs();
    let dir = tempfile::tempdir().unwrap();
    let (gallery, prior) = build_gallery(dir.path());
    let photo = dir.path().join("query.jpg");
    render_photo(&photo);
    let server = Server::start(&gallery, &[], None);
    let driver = Chromedriver::start(&driver_bin, &dir.path().join("chromedriver.log")).unwrap();
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    runtime.block_on(async {
        let browser = driver.session(chromium.as_deref(), 1280, 2200).await.unwrap();
        let result = check_page(&browser, &server, &photo, prior, dir.path()).await;
        if let Err(e) = result {
            let shot = std::env::temp_dir().join("panoloc-browser-failure.png");
            if let Ok(png) = browser.screenshot().await {
                let _ = std::fs::write(&shot, png);
            }
            panic!("{e:#}\nscreenshot: {} (the server's log is above)", shot.display());
        }
        browser.close().await.unwrap();
    });
}

async fn check_page(
    browser: &Client,
    server: &Server,
    photo: &Path,
    prior: (f64, f64),
    dir: &Path,
) -> anyhow::Result<()> {
    use anyhow::{Context, ensure};
    browser.goto(&server.url("/")).await?;
    let title = browser.execute("return document.title", vec![]).await?;
    ensure!(title.as_str().is_some_and(|t| t.contains("panoloc")), "page title {title}");

    // Submitting without a photo says so, without asking the server.
    browser.find(css("#submit")).await?.click().await?;
    let error = browser.find(css("#error")).await?;
    ensure!(error.is_displayed().await? && !error.text().await?.is_empty(), "no error shown without a photo");

    // Not an image: the server's JSON error message is shown.
    let bad = dir.join("not-a-photo.jpg");
    std::fs::write(&bad, b"this is not a JPEG")?;
    let file = browser.find(css("#file")).await?;
    file.send_keys(&bad.display().to_string()).await?;
    browser.find(css("#submit")).await?.click().await?;
    wait_for(browser, "the error answer", Duration::from_secs(60), "return document.body.dataset.state === 'error'")
        .await?;
    let message = browser.find(css("#error")).await?.text().await?;
    ensure!(
        browser.find(css("#error")).await?.is_displayed().await?
            && !message.starts_with("HTTP ")
            && message.contains("HTTP 4"),
        "a bad image should show the server's JSON error message, got {message:?}"
    );

    // The real photo.
    let file = browser.find(css("#file")).await?;
    file.clear().await?;
    file.send_keys(&photo.display().to_string()).await?;
    wait_for(
        browser,
        "the preview",
        Duration::from_secs(10),
        "const p = document.getElementById('preview'); return !p.hidden && p.complete && p.naturalWidth > 0",
    )
    .await?;
    let top_n = browser.find(css("#top_n")).await?;
    top_n.clear().await?;
    top_n.send_keys("5").await?;
    // A GPS prior at the query's panorama, wide enough to keep all five (they are metres apart).
    browser.find(css("#prior summary")).await?.click().await?;
    for (id, value) in [("#lat", prior.0.to_string()), ("#lon", prior.1.to_string()), ("#radius_m", "300".to_owned())] {
        browser.find(css(id)).await?.send_keys(&value).await?;
    }
    browser.find(css("#submit")).await?.click().await?;
    let state = wait_for(
        browser,
        "the answer",
        Duration::from_secs(120),
        "const s = document.body.dataset.state; return s === 'done' || s === 'error' ? s : null",
    )
    .await?;
    ensure!(state == "done", "localize failed: {}", browser.find(css("#error")).await?.text().await?);
    ensure!(!browser.find(css("#error")).await?.is_displayed().await?, "error box still shown after a good answer");

    let results = browser.find_all(css(".result")).await?;
    ensure!(results.len() == 5, "5 results for top_n=5 over 5 panoramas, got {}", results.len());

    // Wait until every overlay is drawn and every image has loaded.
    wait_for(
        browser,
        "overlays and images",
        Duration::from_secs(60),
        "const rs = [...document.querySelectorAll('.result')];
         return rs.every(r => r.dataset.overlay === 'drawn' || r.dataset.overlay === 'wrapped')
           && [...document.querySelectorAll('.result img')].every(i => i.complete && i.naturalWidth > 0)",
    )
    .await
    .context("the thumbnails, the rendered windows and the window overlays")?;

    let first = &results[0];
    let rank = first.attr("data-rank").await?;
    ensure!(rank.as_deref() == Some("1"), "first result rank {rank:?}");
    let ext = first.attr("data-external-id").await?;
    ensure!(
        ext == Some(external_id(QUERY_PANORAMA)),
        "the photo was rendered from {}, got {ext:?}",
        external_id(QUERY_PANORAMA)
    );
    let id: i64 = first.attr("data-panorama-id").await?.context("panorama id")?.parse()?;
    let (status, meta) = server.json(&format!("/v1/panoramas/{id}"));
    ensure!(status == 200, "GET /v1/panoramas/{id}: {status} {meta}");
    let pano_width = meta["width"].as_f64().context("panorama width")?;
    ensure!(meta["external_id"] == json!(external_id(QUERY_PANORAMA)), "{meta}");

    // The matched window sits across the seam, so it is drawn as two boxes that meet the edges.
    let boxes = browser
        .execute(
            "return [...document.querySelectorAll('.result')[0].querySelectorAll('.overlay rect.window-box')]
           .map(r => ({x: +r.getAttribute('x'), width: +r.getAttribute('width'), height: +r.getAttribute('height'),
                       w: r.getBoundingClientRect().width, h: r.getBoundingClientRect().height}))",
            vec![],
        )
        .await?;
    let boxes = boxes.as_array().context("boxes")?;
    ensure!(boxes.len() == 2, "a window across the seam is two boxes, got {boxes:?}");
    let (right, left) = (&boxes[0], &boxes[1]);
    ensure!((right["x"].as_f64().unwrap() + right["width"].as_f64().unwrap() - pano_width).abs() < 0.5, "{boxes:?}");
    ensure!(left["x"].as_f64() == Some(0.0) && left["width"].as_f64().unwrap() > 0.0, "{boxes:?}");
    for b in boxes {
        ensure!(b["w"].as_f64().unwrap() > 1.0 && b["h"].as_f64().unwrap() > 10.0, "box not visible on screen: {b}");
    }
    // The overlay is scaled onto the thumbnail: it covers the image exactly.
    let fit = browser
        .execute(
            "const r = document.querySelector('.result'); const a = r.querySelector('.thumb').getBoundingClientRect();
         const b = r.querySelector('.overlay').getBoundingClientRect();
         return [a.width, a.height, b.width, b.height, Math.abs(a.left - b.left) + Math.abs(a.top - b.top)]",
            vec![],
        )
        .await?;
    let f: Vec<f64> = fit.as_array().context("fit")?.iter().map(|v| v.as_f64().unwrap()).collect();
    ensure!(
        f[0] > 100.0 && (f[0] - f[2]).abs() < 1.0 && (f[1] - f[3]).abs() < 1.0 && f[4] < 1.0,
        "overlay vs thumbnail {f:?}"
    );

    // Score, confidence and the heading arrow.
    let score: f64 = browser.find(css(".result .score")).await?.text().await?.parse().context("score")?;
    ensure!(score > 0.0 && score <= 1.0, "score {score}");
    ensure!(!browser.find(css(".result .confidence")).await?.text().await?.is_empty(), "confidence shown");
    ensure!(
        browser.find(css(".result .heading-arrow")).await?.is_displayed().await?,
        "the heading arrow of the best match"
    );
    let needle = browser.find(css(".result .heading-arrow .needle")).await?.attr("transform").await?;
    ensure!(needle.as_deref().is_some_and(|t| t.starts_with("rotate(")), "needle {needle:?}");
    let unknown = browser.execute(
        &format!(
            "const r = document.querySelector('.result[data-external-id=\"{}\"]');
             return r && [r.querySelector('.heading').classList.contains('heading-unknown'),
                          getComputedStyle(r.querySelector('.heading-arrow')).display, r.querySelector('.heading-text').textContent.trim()]",
            external_id(NO_HEADING_PANORAMA)
        ),
        vec![],
    ).await?;
    ensure!(
        unknown[0] == true && unknown[1] == "none" && unknown[2] == "unknown",
        "no heading must read unknown: {unknown}"
    );

    // The map: one labelled point per hit, rank 1 highlighted, all inside the drawing.
    ensure!(!browser.find_all(css("#map .prior")).await?.is_empty(), "the GPS prior is marked on the map");
    let circles = browser.find_all(css("#map circle")).await?;
    ensure!(circles.len() == 5, "5 hits on the map, got {}", circles.len());
    let labels = browser.execute(
        "const svg = document.getElementById('map'); const box = svg.viewBox.baseVal;
         return [...svg.querySelectorAll('.hit')].map(g => { const c = g.querySelector('circle');
           const x = +c.getAttribute('cx'), y = +c.getAttribute('cy');
           return [g.querySelector('text').textContent, g.classList.contains('best'), x >= 0 && x <= box.width && y >= 0 && y <= box.height]; })",
        vec![],
    ).await?;
    let labels = labels.as_array().context("labels")?;
    let mut ranks: Vec<String> = labels.iter().map(|l| l[0].as_str().unwrap().to_owned()).collect();
    ranks.sort();
    ensure!(ranks == ["1", "2", "3", "4", "5"], "map labels {labels:?}");
    ensure!(labels.iter().all(|l| l[2] == true), "every point inside the map: {labels:?}");
    ensure!(labels.iter().filter(|l| l[1] == true).map(|l| &l[0]).eq([&json!("1")]), "rank 1 marked best: {labels:?}");

    let png = browser.screenshot().await?;
    ensure!(png.starts_with(b"\x89PNG"), "screenshot is a PNG");
    let shot = std::env::temp_dir().join("panoloc-browser.png");
    std::fs::write(&shot, &png)?;
    eprintln!("browser test screenshot: {}", shot.display());

    // A phone-width viewport lays the page out without horizontal scrolling.
    browser.set_window_size(390, 2400).await?;
    let overflow = wait_for(
        browser,
        "the narrow layout",
        Duration::from_secs(5),
        "return window.innerWidth <= 420 ? [document.documentElement.scrollWidth, window.innerWidth] : null",
    )
    .await?;
    ensure!(overflow[0].as_f64() <= overflow[1].as_f64(), "horizontal overflow at phone width: {overflow}");
    std::fs::write(std::env::temp_dir().join("panoloc-browser-phone.png"), browser.screenshot().await?)?;
    Ok(())
}
