//! PostgreSQL instances of a test's own: a primary and streaming replicas of it, each in a data
//! directory under one temporary directory, on its own loopback port, from the binaries that
//! `scripts/postgres.sh` installed. For tests that stop and start the database (the shared test
//! server is every other test's, so they must not stop it).
//!
//! PostgreSQL refuses to run as root, so when the test runs as root, `initdb`, `pg_ctl` and
//! `pg_basebackup` run as `nobody` through `setpriv`, as the script runs them, and the
//! directories they write are `nobody`'s. Trust authentication on loopback, replication
//! included (initdb's `--auth=trust` writes both into pg_hba.conf): a test server only.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The directory of the PostgreSQL binaries, or None (with a message) when the test is to skip:
/// the same gate as `common::postgres` (PANOLOC_TEST_DATABASE_URL set means the script's Postgres
/// is installed; PANOLOC_REQUIRE_POSTGRES=1 makes a skip a failure). PANOLOC_PG_BIN overrides.
pub fn binaries(test: &str) -> Option<PathBuf> {
    super::postgres::test_server_url(test)?;
    let bin = match std::env::var("PANOLOC_PG_BIN").ok().filter(|b| !b.is_empty()) {
        Some(bin) => PathBuf::from(bin),
        None => {
            let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/postgres.sh");
            let out = Command::new("bash").arg(&script).arg("bin").output().expect("running scripts/postgres.sh bin");
            assert!(
                out.status.success(),
                "PANOLOC_TEST_DATABASE_URL is set but `scripts/postgres.sh bin` failed (set PANOLOC_PG_BIN to the \
                 directory holding pg_ctl): {}",
                String::from_utf8_lossy(&out.stderr)
            );
            PathBuf::from(String::from_utf8(out.stdout).unwrap().trim())
        }
    };
    assert!(bin.join("pg_ctl").is_file(), "no pg_ctl in {}", bin.display());
    Some(bin)
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions and cannot fail.
    unsafe { libc::geteuid() == 0 }
}

/// A command run as the owner of the data directories (`nobody` when the test is root).
fn as_owner(program: &Path) -> Command {
    if is_root() {
        let mut command = Command::new("setpriv");
        command.args(["--reuid=nobody", "--regid=nogroup", "--clear-groups"]).arg(program);
        command
    } else {
        Command::new(program)
    }
}

/// A directory the data directories' owner may write.
fn owned_dir(path: &Path) {
    std::fs::create_dir_all(path).unwrap();
    if is_root() {
        let status = Command::new("chown").arg("nobody:nogroup").arg(path).status().unwrap();
        assert!(status.success(), "chown nobody {}", path.display());
    }
}

fn run(command: &mut Command, what: &str) {
    let out = command.stdin(Stdio::null()).output().unwrap_or_else(|e| panic!("{what}: {e}"));
    assert!(
        out.status.success(),
        "{what}: {}\n{}{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A free loopback port (free when asked; PostgreSQL binds it a moment later).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// The temporary directory every instance of one test lives in; removed when dropped (after
/// the instances in it, which must be dropped first).
pub struct Workspace {
    dir: tempfile::TempDir,
}

impl Workspace {
    pub fn create() -> Self {
        let dir = tempfile::Builder::new().prefix("panoloc-cluster.").tempdir().unwrap();
        // `nobody` must reach the data directories inside.
        std::fs::set_permissions(dir.path(), std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
        Self { dir }
    }

    pub fn path(&self) -> &Path {
        self.dir.path()
    }
}

/// One PostgreSQL instance: stopped (`-m immediate`) when dropped, whatever state the test left it in.
pub struct Instance {
    bin: PathBuf,
    /// Holds `pg` (the data directory), `log` and the Unix socket.
    home: PathBuf,
    pub port: u16,
    running: bool,
}

impl Instance {
    /// A new primary: initdb, loopback on a free port, started.
    pub fn primary(bin: &Path, workspace: &Workspace, name: &str) -> Self {
        let home = workspace.path().join(name);
        owned_dir(&home);
        let data = home.join("pg");
        run(
            as_owner(&bin.join("initdb")).arg("-D").arg(&data).args([
                "-U",
                "postgres",
                "--auth=trust",
                "-E",
                "UTF8",
                "--locale=C",
            ]),
            "initdb",
        );
        let mut instance = Self { bin: bin.to_path_buf(), home, port: free_port(), running: false };
        instance.configure();
        instance.start();
        instance
    }

    /// A streaming replica of this (running) primary: `pg_basebackup -R` (which writes the
    /// standby's primary_conninfo and standby.signal), its own port, started.
    pub fn replica(&self, workspace: &Workspace, name: &str) -> Self {
        let home = workspace.path().join(name);
        owned_dir(&home);
        run(
            as_owner(&self.bin.join("pg_basebackup"))
                .args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-U", "postgres", "-D"])
                .arg(home.join("pg"))
                // A fast checkpoint: the default spreads it over minutes.
                .args(["-R", "-X", "stream", "-c", "fast"]),
            "pg_basebackup",
        );
        let mut replica = Self { bin: self.bin.clone(), home, port: free_port(), running: false };
        replica.configure();
        replica.start();
        replica
    }

    /// Appended settings win over the ones before them (a replica's copy of the primary's).
    fn configure(&self) {
        use std::io::Write;
        let conf = self.home.join("pg/postgresql.conf");
        let mut file = std::fs::OpenOptions::new().append(true).open(&conf).unwrap();
        writeln!(
            file,
            "listen_addresses = '127.0.0.1'\nport = {}\nunix_socket_directories = '{}'\nmax_connections = 100\n\
             fsync = off\nwal_level = replica\nhot_standby = on\nwal_receiver_status_interval = 1s",
            self.port,
            self.home.display()
        )
        .unwrap();
    }

    pub fn start(&mut self) {
        run(
            as_owner(&self.bin.join("pg_ctl"))
                .arg("-D")
                .arg(self.home.join("pg"))
                .arg("-l")
                .arg(self.home.join("log"))
                .args(["-w", "-t", "60", "start"]),
            "pg_ctl start",
        );
        self.running = true;
    }

    /// `pg_ctl stop` in `mode` (`fast`: sessions are ended, then a clean shutdown).
    pub fn stop(&mut self, mode: &str) {
        run(
            as_owner(&self.bin.join("pg_ctl"))
                .arg("-D")
                .arg(self.home.join("pg"))
                .args(["-m", mode, "-w", "-t", "60", "stop"]),
            "pg_ctl stop",
        );
        self.running = false;
    }

    pub fn url(&self, database: &str) -> String {
        format!("postgres://postgres@127.0.0.1:{}/{database}", self.port)
    }

    /// Runs SQL through psql; its output, unaligned and without headers.
    pub fn psql(&self, database: &str, sql: &str) -> String {
        let out = Command::new(self.bin.join("psql"))
            .args([
                "-X",
                "-q",
                "-At",
                "-h",
                "127.0.0.1",
                "-p",
                &self.port.to_string(),
                "-U",
                "postgres",
                "-d",
                database,
            ])
            .args(["-v", "ON_ERROR_STOP=1", "-c", sql])
            .stdin(Stdio::null())
            .output()
            .unwrap();
        assert!(out.status.success(), "psql {sql}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap().trim().to_string()
    }
}

impl Drop for Instance {
    fn drop(&mut self) {
        if self.running {
            let _ = as_owner(&self.bin.join("pg_ctl"))
                .arg("-D")
                .arg(self.home.join("pg"))
                .args(["-m", "immediate", "-w", "-t", "30", "stop"])
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .status();
        }
    }
}
