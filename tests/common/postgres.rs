//! A fresh database per test on the server `scripts/postgres.sh` started (`.ci/run` exports its
//! URL as PANOLOC_TEST_DATABASE_URL). Without the URL a test skips, saying so, unless
//! PANOLOC_REQUIRE_POSTGRES=1 (as `.ci/run` sets it): then it fails, so CI cannot skip silently.

use std::sync::atomic::{AtomicU32, Ordering};

use sqlx::Connection;

/// The test server's URL (PANOLOC_TEST_DATABASE_URL), or None with a message when the test is to
/// skip; with PANOLOC_REQUIRE_POSTGRES=1 a skip is a failure instead.
pub fn test_server_url(test: &str) -> Option<String> {
    let url = std::env::var("PANOLOC_TEST_DATABASE_URL").ok().filter(|u| !u.is_empty());
    if url.is_none() {
        let required = std::env::var("PANOLOC_REQUIRE_POSTGRES").is_ok_and(|v| v == "1");
        assert!(
            !required,
            "PANOLOC_REQUIRE_POSTGRES=1 but PANOLOC_TEST_DATABASE_URL is unset: start scripts/postgres.sh"
        );
        eprintln!(
            "{test}: skipped, no PostgreSQL (set PANOLOC_TEST_DATABASE_URL, e.g. from `scripts/postgres.sh start`)"
        );
    }
    url
}

/// The URL of a new, empty database, or None (with a message) when there is no server to use.
pub async fn fresh_database(test: &str) -> Option<String> {
    let base = test_server_url(test)?;
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let name = format!("panoloc_test_{}_{}", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed));
    let mut admin = sqlx::PgConnection::connect(&base).await.expect("connecting to PANOLOC_TEST_DATABASE_URL");
    sqlx::query(&format!("DROP DATABASE IF EXISTS {name}")).execute(&mut admin).await.unwrap();
    sqlx::query(&format!("CREATE DATABASE {name}")).execute(&mut admin).await.unwrap();
    admin.close().await.unwrap();
    let (server, _) = base.rsplit_once('/').expect("a URL ending in /database");
    Some(format!("{server}/{name}"))
}
