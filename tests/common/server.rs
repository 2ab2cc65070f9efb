//! A real `panoloc serve` child process on loopback, over a gallery built by the real CLI, and a
//! small HTTP client (ureq) that never treats a 4xx/5xx as a transport error.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

pub const ADMIN_TOKEN: &str = "test-admin-token-0123456789";

pub fn panoloc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_panoloc"))
}

/// A gallery of geovisio panoramas 1-4 (5 is left out, for ingest tests), built once per test
/// binary; callers get their own copy.
pub fn base_gallery_copy() -> (tempfile::TempDir, PathBuf) {
    static BASE: OnceLock<(tempfile::TempDir, PathBuf)> = OnceLock::new();
    let (_, base) = BASE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let gallery = dir.path().join("gallery");
        let panoramas = super::geovisio_panoramas();
        let status = panoloc()
            .arg("index")
            .arg("--gallery")
            .arg(&gallery)
            .args(&panoramas[..4])
            .stdout(Stdio::null())
            .status()
            .unwrap();
        assert!(status.success(), "indexing the base gallery failed");
        (dir, gallery)
    });
    let copy = tempfile::tempdir().unwrap();
    let target = copy.path().join("gallery");
    copy_dir(base, &target);
    (copy, target)
}

/// Which store a test's server runs over.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreKind {
    Embedded,
    Postgres,
}

/// The base gallery (geovisio 1-4) in one store, the test's own: a directory copy, or a fresh
/// database on the test server filled by `gallery migrate` (ids, settings and calibration kept).
pub enum BaseGallery {
    Dir(tempfile::TempDir, PathBuf),
    Database(String),
}

impl BaseGallery {
    /// None (with a message) when `store` is Postgres and there is no test server to use.
    pub fn copy(store: StoreKind, test: &str) -> Option<Self> {
        let (dir, gallery) = base_gallery_copy();
        if store == StoreKind::Embedded {
            return Some(Self::Dir(dir, gallery));
        }
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let url = rt.block_on(super::postgres::fresh_database(test))?;
        let out = panoloc().args(["gallery", "migrate", "--from"]).arg(&gallery).args(["--to", &url]).output().unwrap();
        assert!(out.status.success(), "gallery migrate: {}", String::from_utf8_lossy(&out.stderr));
        Some(Self::Database(url))
    }

    pub fn gallery(&self) -> Gallery<'_> {
        match self {
            Self::Dir(_, path) => Gallery::Dir(path),
            Self::Database(url) => Gallery::Database(url),
        }
    }

    /// `panoloc serve` over it, ready.
    pub fn serve(&self, extra: &[&str], token: Option<&str>) -> Server {
        Server::start_at(self.gallery(), extra, token, &[], Stdio::inherit())
    }

    /// The store's own consistency check (`Store::verify`): the problems it finds.
    pub fn verify(&self) -> Vec<String> {
        use panoloc::gallery::{Access, Store};
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        rt.block_on(async {
            match self {
                Self::Dir(_, path) => {
                    let gallery = panoloc::gallery::Gallery::open(path, Access::ReadOnly, None).await.unwrap();
                    gallery.verify().await.unwrap()
                }
                Self::Database(url) => {
                    let store = panoloc::pgstore::PgStore::open(url, None, &Default::default()).await.unwrap();
                    store.verify().await.unwrap()
                }
            }
        })
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let dest = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &dest);
        } else {
            std::fs::copy(entry.path(), &dest).unwrap();
        }
    }
}

/// Where a served gallery is.
#[derive(Clone, Copy)]
pub enum Gallery<'a> {
    Dir(&'a Path),
    /// A PostgreSQL + pgvector gallery's URL.
    Database(&'a str),
}

pub struct Server {
    pub child: Child,
    pub base: String,
    pub agent: ureq::Agent,
}

impl Server {
    /// Starts `panoloc serve` on a free port with `extra` flags and waits until it is ready.
    pub fn start(gallery: &Path, extra: &[&str], token: Option<&str>) -> Self {
        Self::start_with_env(gallery, extra, token, &[])
    }

    /// [`Server::start`] with environment variables set for the child.
    pub fn start_with_env(gallery: &Path, extra: &[&str], token: Option<&str>, env: &[(&str, &str)]) -> Self {
        Self::start_with_stderr(gallery, extra, token, env, Stdio::inherit())
    }

    /// [`Server::start_with_env`] with the child's stderr (its log) sent to `stderr`.
    pub fn start_with_stderr(
        gallery: &Path,
        extra: &[&str],
        token: Option<&str>,
        env: &[(&str, &str)],
        stderr: Stdio,
    ) -> Self {
        Self::start_at(Gallery::Dir(gallery), extra, token, env, stderr)
    }

    /// `panoloc serve` over a gallery directory or a PostgreSQL database (`--database-url`).
    pub fn start_at(
        gallery: Gallery<'_>,
        extra: &[&str],
        token: Option<&str>,
        env: &[(&str, &str)],
        stderr: Stdio,
    ) -> Self {
        let server = Self::launch(gallery, extra, token, env, stderr);
        server.wait_ready(Duration::from_secs(120));
        server
    }

    /// [`Server::start_at`] without waiting for `/readyz`: once it is listening.
    pub fn launch(
        gallery: Gallery<'_>,
        extra: &[&str],
        token: Option<&str>,
        env: &[(&str, &str)],
        stderr: Stdio,
    ) -> Self {
        let mut command = panoloc();
        command.arg("serve");
        match gallery {
            Gallery::Dir(dir) => command.arg("--gallery").arg(dir),
            Gallery::Database(url) => command.args(["--database-url", url]),
        };
        command
            .args(["--addr", "127.0.0.1:0"])
            .args(extra)
            .env_remove("PANOLOC_ADMIN_TOKEN")
            .env_remove("PANOLOC_READ_ONLY")
            // The caller's environment never picks the store: the flags above do.
            .env_remove("PANOLOC_DATABASE_URL")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(stderr);
        if let Some(token) = token {
            command.env("PANOLOC_ADMIN_TOKEN", token);
        }
        let mut child = command.spawn().unwrap();
        let stdout = child.stdout.take().unwrap();
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line).unwrap();
        let base =
            line.trim().strip_prefix("listening on ").unwrap_or_else(|| panic!("unexpected line {line:?}")).to_string();
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(120)))
            .build()
            .into();
        Self { child, base, agent }
    }

    /// Polls `/readyz` until it answers 200, for at most `limit`.
    pub fn wait_ready(&self, limit: Duration) {
        let start = Instant::now();
        loop {
            if let Ok(r) = self.get("/readyz")
                && r.0 == 200
            {
                break;
            }
            assert!(start.elapsed() < limit, "server not ready after {limit:?}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Sends the process a signal by name (`STOP`, `CONT`, ...).
    pub fn signal(&self, name: &str) {
        let status = Command::new("kill").arg(format!("-{name}")).arg(self.child.id().to_string()).status().unwrap();
        assert!(status.success(), "kill -{name} {}", self.child.id());
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// (status, headers, body bytes).
    pub fn get(&self, path: &str) -> Result<(u16, ureq::http::HeaderMap, Vec<u8>), ureq::Error> {
        let mut r = self.agent.get(&self.url(path)).call()?;
        let body = r.body_mut().with_config().limit(256 << 20).read_to_vec()?;
        Ok((r.status().as_u16(), r.headers().clone(), body))
    }

    pub fn request(
        &self,
        method: &str,
        path: &str,
        content_type: Option<&str>,
        token: Option<&str>,
        body: &[u8],
    ) -> (u16, ureq::http::HeaderMap, Vec<u8>) {
        let mut builder = ureq::http::Request::builder().method(method).uri(self.url(path));
        if let Some(ct) = content_type {
            builder = builder.header("content-type", ct);
        }
        if let Some(token) = token {
            builder = builder.header("authorization", format!("Bearer {token}"));
        }
        let request = builder.body(body.to_vec()).unwrap();
        let mut r = self.agent.run(request).unwrap();
        let body = r.body_mut().with_config().limit(256 << 20).read_to_vec().unwrap();
        (r.status().as_u16(), r.headers().clone(), body)
    }

    pub fn json(&self, path: &str) -> (u16, serde_json::Value) {
        let (status, _, body) = self.get(path).unwrap();
        (
            status,
            serde_json::from_slice(&body).unwrap_or_else(|_| panic!("not JSON: {}", String::from_utf8_lossy(&body))),
        )
    }

    /// Kills the process at once (SIGKILL): no graceful anything.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGTERM, then waits for a clean exit.
    pub fn terminate(mut self) -> std::process::ExitStatus {
        let _ = Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
        self.child.wait().unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A multipart/form-data body with text fields and one file part named `image`.
pub fn multipart(fields: &[(&str, &str)], image: Option<(&[u8], &str)>) -> (String, Vec<u8>) {
    let boundary = "panoloc-test-boundary-7d1f";
    let mut body = Vec::new();
    for (name, value) in fields {
        body.extend_from_slice(
            format!("--{boundary}\r\ncontent-disposition: form-data; name=\"{name}\"\r\n\r\n{value}\r\n").as_bytes(),
        );
    }
    if let Some((bytes, content_type)) = image {
        body.extend_from_slice(
            format!(
                "--{boundary}\r\ncontent-disposition: form-data; name=\"image\"; filename=\"photo\"\r\ncontent-type: {content_type}\r\n\r\n"
            )
            .as_bytes(),
        );
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// One form part: (name, filename, content type, bytes).
pub type Part<'a> = (&'a str, Option<&'a str>, Option<&'a str>, &'a [u8]);

/// A multipart/form-data body of arbitrary parts.
pub fn multipart_parts(parts: &[Part]) -> (String, Vec<u8>) {
    let boundary = "panoloc-test-boundary-7d1f";
    let mut body = Vec::new();
    for (name, filename, content_type, bytes) in parts {
        let mut head = format!("--{boundary}\r\ncontent-disposition: form-data; name=\"{name}\"");
        if let Some(filename) = filename {
            head.push_str(&format!("; filename=\"{filename}\""));
        }
        head.push_str("\r\n");
        if let Some(content_type) = content_type {
            head.push_str(&format!("content-type: {content_type}\r\n"));
        }
        head.push_str("\r\n");
        body.extend_from_slice(head.as_bytes());
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// A pinhole view of a panorama file (4:3, 60° FoV, level), as JPEG bytes.
pub fn rendered_view(panorama: &Path, yaw_deg: f64) -> Vec<u8> {
    let image = panoloc::encoder::preprocess::open_image(panorama, 1 << 30).unwrap();
    let view = panoloc::windows::gnomonic::View::level(yaw_deg, 60.0, 640, 480).render(&image);
    let mut out = Vec::new();
    view.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Jpeg).unwrap();
    out
}

/// The `code` of an API error body (`{"error": {"code", "message"}}`); panics on any other body.
pub fn error_code(body: &serde_json::Value) -> &str {
    body["error"]["code"].as_str().unwrap_or_else(|| panic!("not an error body: {body}"))
}

/// Polls `check` every 100 ms until it holds, for at most `limit`; how long it took.
pub fn eventually(limit: Duration, what: &str, mut check: impl FnMut() -> bool) -> Duration {
    let start = Instant::now();
    while !check() {
        assert!(start.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(100));
    }
    start.elapsed()
}

/// One `localize --json` answer's results as (panorama id, best window index, score), in rank order.
pub fn ranked_results(answer: &serde_json::Value) -> Vec<(i64, u64, f64)> {
    answer["results"]
        .as_array()
        .unwrap_or_else(|| panic!("no results: {answer}"))
        .iter()
        .map(|r| {
            (r["panorama_id"].as_i64().unwrap(), r["window"]["index"].as_u64().unwrap(), r["score"].as_f64().unwrap())
        })
        .collect()
}
