//! The web page in a real browser: `panoloc serve` over a gallery of the geovisio panoramas,
//! headless Chromium driven through chromedriver (W3C WebDriver over HTTP).
//!
//! Needs Debian's `chromium` and `chromium-driver` (or `PANOLOC_CHROMEDRIVER` / `PANOLOC_CHROMIUM`),
//! so it is `#[ignore]`d: a plain `cargo test` lists it as ignored rather than reporting a pass for
//! a test that did not run. Run it with `cargo test --test browser -- --ignored` (`.ci/run` does).
//! Asked for without a browser, it fails with the install command.

mod common;
#[path = "common/webdriver.rs"]
mod webdriver;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use panoloc::encoder::preprocess;
use panoloc::eval::queries::{QueryParams, render_query};
use serde_json::{Value, json};
use webdriver::{ChildGuard, Chromedriver, Session, agent, find_program, free_port};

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

/// `panoloc serve` on a free loopback port, killed when dropped.
struct Server {
    url: String,
    log: PathBuf,
    _child: ChildGuard,
}

impl Server {
    fn start(gallery: &Path, log: PathBuf) -> Self {
        let port = free_port();
        let log_file = std::fs::File::create(&log).unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_panoloc"))
            .arg("serve")
            .arg("--gallery")
            .arg(gallery)
            .arg("--addr")
            .arg(format!("127.0.0.1:{port}"))
            .stdin(Stdio::null())
            .stdout(log_file.try_clone().unwrap())
            .stderr(log_file)
            .spawn()
            .unwrap();
        let mut child = ChildGuard(child);
        let url = format!("http://127.0.0.1:{port}");
        let http = agent(Duration::from_secs(5));
        let deadline = Instant::now() + Duration::from_secs(180);
        loop {
            if let Some(status) = child.0.try_wait().unwrap() {
                panic!("panoloc serve exited with {status}:\n{}", std::fs::read_to_string(&log).unwrap_or_default());
            }
            if http.get(format!("{url}/readyz")).call().is_ok_and(|r| r.status() == 200) {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "server not ready in 180 s:\n{}",
                std::fs::read_to_string(&log).unwrap()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        Self { url, log, _child: child }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn get_json(&self, path: &str) -> Value {
        let mut r = agent(Duration::from_secs(30)).get(format!("{}{path}", self.url)).call().unwrap();
        assert_eq!(r.status(), 200, "GET {path}");
        serde_json::from_str(&r.body_mut().read_to_string().unwrap()).unwrap()
    }
}

#[test]
#[ignore = "needs chromium and chromium-driver (apt-get install chromium chromium-driver); run with `cargo test --test browser -- --ignored`"]
fn the_page_localizes_an_uploaded_photo() {
    let (driver_bin, chromium) = browser_programs();
    let dir = tempfile::tempdir().unwrap();
    let (gallery, prior) = build_gallery(dir.path());
    let photo = dir.path().join("query.jpg");
    render_photo(&photo);
    let server = Server::start(&gallery, dir.path().join("serve.log"));
    let driver = Chromedriver::start(&driver_bin, &dir.path().join("chromedriver.log")).unwrap();
    let browser = Session::new(&driver, chromium.as_deref(), 1280, 2200).unwrap();

    let result = check_page(&browser, &server, &photo, prior, dir.path());
    if let Err(e) = result {
        let shot = std::env::temp_dir().join("panoloc-browser-failure.png");
        if let Ok(png) = browser.screenshot() {
            let _ = std::fs::write(&shot, png);
        }
        panic!("{e:#}\nscreenshot: {}\nserver log:\n{}", shot.display(), server.log());
    }
}

fn check_page(browser: &Session, server: &Server, photo: &Path, prior: (f64, f64), dir: &Path) -> anyhow::Result<()> {
    use anyhow::{Context, ensure};
    browser.goto(&format!("{}/", server.url))?;
    let title = browser.execute("return document.title", vec![])?;
    ensure!(title.as_str().is_some_and(|t| t.contains("panoloc")), "page title {title}");

    // Submitting without a photo says so, without asking the server.
    browser.click(&browser.find("#submit")?)?;
    let error = browser.find("#error")?;
    ensure!(browser.is_displayed(&error)? && !browser.text(&error)?.is_empty(), "no error shown without a photo");

    // Not an image: the server's JSON error message is shown.
    let bad = dir.join("not-a-photo.jpg");
    std::fs::write(&bad, b"this is not a JPEG")?;
    let file = browser.find("#file")?;
    browser.send_keys(&file, &bad.display().to_string())?;
    browser.click(&browser.find("#submit")?)?;
    browser.wait_for("the error answer", Duration::from_secs(60), "return document.body.dataset.state === 'error'")?;
    let message = browser.text(&browser.find("#error")?)?;
    ensure!(
        browser.is_displayed(&browser.find("#error")?)? && !message.starts_with("HTTP ") && message.contains("HTTP 4"),
        "a bad image should show the server's JSON error message, got {message:?}"
    );

    // The real photo.
    let file = browser.find("#file")?;
    browser.clear(&file)?;
    browser.send_keys(&file, &photo.display().to_string())?;
    browser.wait_for(
        "the preview",
        Duration::from_secs(10),
        "const p = document.getElementById('preview'); return !p.hidden && p.complete && p.naturalWidth > 0",
    )?;
    let top_n = browser.find("#top_n")?;
    browser.clear(&top_n)?;
    browser.send_keys(&top_n, "5")?;
    // A GPS prior at the query's panorama, wide enough to keep all five (they are metres apart).
    browser.click(&browser.find("#prior summary")?)?;
    for (id, value) in [("#lat", prior.0.to_string()), ("#lon", prior.1.to_string()), ("#radius_m", "300".to_owned())] {
        browser.send_keys(&browser.find(id)?, &value)?;
    }
    browser.click(&browser.find("#submit")?)?;
    let state = browser.wait_for(
        "the answer",
        Duration::from_secs(120),
        "const s = document.body.dataset.state; return s === 'done' || s === 'error' ? s : null",
    )?;
    ensure!(state == "done", "localize failed: {}", browser.text(&browser.find("#error")?)?);
    ensure!(!browser.is_displayed(&browser.find("#error")?)?, "error box still shown after a good answer");

    let results = browser.find_all(".result")?;
    ensure!(results.len() == 5, "5 results for top_n=5 over 5 panoramas, got {}", results.len());

    // Wait until every overlay is drawn and every image has loaded.
    browser
        .wait_for(
            "overlays and images",
            Duration::from_secs(60),
            "const rs = [...document.querySelectorAll('.result')];
         return rs.every(r => r.dataset.overlay === 'drawn' || r.dataset.overlay === 'wrapped')
           && [...document.querySelectorAll('.result img')].every(i => i.complete && i.naturalWidth > 0)",
        )
        .context("the thumbnails, the rendered windows and the window overlays")?;

    let first = &results[0];
    let rank = browser.attribute(first, "data-rank")?;
    ensure!(rank.as_deref() == Some("1"), "first result rank {rank:?}");
    let ext = browser.attribute(first, "data-external-id")?;
    ensure!(
        ext == Some(external_id(QUERY_PANORAMA)),
        "the photo was rendered from {}, got {ext:?}",
        external_id(QUERY_PANORAMA)
    );
    let id: i64 = browser.attribute(first, "data-panorama-id")?.context("panorama id")?.parse()?;
    let meta = server.get_json(&format!("/v1/panoramas/{id}"));
    let pano_width = meta["width"].as_f64().context("panorama width")?;
    ensure!(meta["external_id"] == json!(external_id(QUERY_PANORAMA)), "{meta}");

    // The matched window sits across the seam, so it is drawn as two boxes that meet the edges.
    let boxes = browser.execute(
        "return [...document.querySelectorAll('.result')[0].querySelectorAll('.overlay rect.window-box')]
           .map(r => ({x: +r.getAttribute('x'), width: +r.getAttribute('width'), height: +r.getAttribute('height'),
                       w: r.getBoundingClientRect().width, h: r.getBoundingClientRect().height}))",
        vec![],
    )?;
    let boxes = boxes.as_array().context("boxes")?;
    ensure!(boxes.len() == 2, "a window across the seam is two boxes, got {boxes:?}");
    let (right, left) = (&boxes[0], &boxes[1]);
    ensure!((right["x"].as_f64().unwrap() + right["width"].as_f64().unwrap() - pano_width).abs() < 0.5, "{boxes:?}");
    ensure!(left["x"].as_f64() == Some(0.0) && left["width"].as_f64().unwrap() > 0.0, "{boxes:?}");
    for b in boxes {
        ensure!(b["w"].as_f64().unwrap() > 1.0 && b["h"].as_f64().unwrap() > 10.0, "box not visible on screen: {b}");
    }
    // The overlay is scaled onto the thumbnail: it covers the image exactly.
    let fit = browser.execute(
        "const r = document.querySelector('.result'); const a = r.querySelector('.thumb').getBoundingClientRect();
         const b = r.querySelector('.overlay').getBoundingClientRect();
         return [a.width, a.height, b.width, b.height, Math.abs(a.left - b.left) + Math.abs(a.top - b.top)]",
        vec![],
    )?;
    let f: Vec<f64> = fit.as_array().context("fit")?.iter().map(|v| v.as_f64().unwrap()).collect();
    ensure!(
        f[0] > 100.0 && (f[0] - f[2]).abs() < 1.0 && (f[1] - f[3]).abs() < 1.0 && f[4] < 1.0,
        "overlay vs thumbnail {f:?}"
    );

    // Score, confidence and the heading arrow.
    let score: f64 = browser.text(&browser.find(".result .score")?)?.parse().context("score")?;
    ensure!(score > 0.0 && score <= 1.0, "score {score}");
    ensure!(!browser.text(&browser.find(".result .confidence")?)?.is_empty(), "confidence shown");
    ensure!(browser.is_displayed(&browser.find(".result .heading-arrow")?)?, "the heading arrow of the best match");
    let needle = browser.attribute(&browser.find(".result .heading-arrow .needle")?, "transform")?;
    ensure!(needle.as_deref().is_some_and(|t| t.starts_with("rotate(")), "needle {needle:?}");
    let unknown = browser.execute(
        &format!(
            "const r = document.querySelector('.result[data-external-id=\"{}\"]');
             return r && [r.querySelector('.heading').classList.contains('heading-unknown'),
                          getComputedStyle(r.querySelector('.heading-arrow')).display, r.querySelector('.heading-text').textContent.trim()]",
            external_id(NO_HEADING_PANORAMA)
        ),
        vec![],
    )?;
    ensure!(
        unknown[0] == true && unknown[1] == "none" && unknown[2] == "unknown",
        "no heading must read unknown: {unknown}"
    );

    // The map: one labelled point per hit, rank 1 highlighted, all inside the drawing.
    ensure!(!browser.find_all("#map .prior")?.is_empty(), "the GPS prior is marked on the map");
    let circles = browser.find_all("#map circle")?;
    ensure!(circles.len() == 5, "5 hits on the map, got {}", circles.len());
    let labels = browser.execute(
        "const svg = document.getElementById('map'); const box = svg.viewBox.baseVal;
         return [...svg.querySelectorAll('.hit')].map(g => { const c = g.querySelector('circle');
           const x = +c.getAttribute('cx'), y = +c.getAttribute('cy');
           return [g.querySelector('text').textContent, g.classList.contains('best'), x >= 0 && x <= box.width && y >= 0 && y <= box.height]; })",
        vec![],
    )?;
    let labels = labels.as_array().context("labels")?;
    let mut ranks: Vec<String> = labels.iter().map(|l| l[0].as_str().unwrap().to_owned()).collect();
    ranks.sort();
    ensure!(ranks == ["1", "2", "3", "4", "5"], "map labels {labels:?}");
    ensure!(labels.iter().all(|l| l[2] == true), "every point inside the map: {labels:?}");
    ensure!(labels.iter().filter(|l| l[1] == true).map(|l| &l[0]).eq([&json!("1")]), "rank 1 marked best: {labels:?}");

    let png = browser.screenshot()?;
    ensure!(png.starts_with(b"\x89PNG"), "screenshot is a PNG");
    let shot = std::env::temp_dir().join("panoloc-browser.png");
    std::fs::write(&shot, &png)?;
    eprintln!("browser test screenshot: {}", shot.display());

    // A phone-width viewport lays the page out without horizontal scrolling.
    browser.set_window_size(390, 2400)?;
    let overflow = browser.wait_for(
        "the narrow layout",
        Duration::from_secs(5),
        "return window.innerWidth <= 420 ? [document.documentElement.scrollWidth, window.innerWidth] : null",
    )?;
    ensure!(overflow[0].as_f64() <= overflow[1].as_f64(), "horizontal overflow at phone width: {overflow}");
    std::fs::write(std::env::temp_dir().join("panoloc-browser-phone.png"), browser.screenshot()?)?;
    Ok(())
}
