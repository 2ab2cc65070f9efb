//! `panoloc health [--addr ADDR]`: asks a running server's `/healthz` and exits 0 when it answers
//! 200, 1 otherwise.
//!
//! It is the Docker image's HEALTHCHECK. It reads the address from `PANOLOC_ADDR` as `serve` does,
//! so a container started with another port is probed on that port (a fixed
//! `curl http://127.0.0.1:8080/healthz` marked it unhealthy), and the runtime image needs no curl.

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::time::Duration;

use anyhow::{Context, bail};
use clap::Args;

#[derive(Args)]
pub struct HealthArgs {
    /// The server's listen address, as given to `serve` (an unspecified address such as
    /// 0.0.0.0 is probed on loopback).
    #[arg(long, default_value = "127.0.0.1:8080", env = "PANOLOC_ADDR")]
    addr: SocketAddr,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 3)]
    timeout_s: u64,
    /// Print `{"ok", "url", "status"}` instead of text; the exit status is the same.
    #[arg(long)]
    json: bool,
}

pub fn run(args: HealthArgs) -> anyhow::Result<()> {
    let url = format!("http://{}/healthz", probe_addr(args.addr));
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .timeout_global(Some(Duration::from_secs(args.timeout_s.max(1))))
        .proxy(None)
        .http_status_as_error(false)
        .build()
        .into();
    let response = agent.get(&url).call().with_context(|| format!("GET {url}"));
    let status = response.as_ref().ok().map(|r| r.status().as_u16());
    if args.json {
        println!("{}", serde_json::json!({"ok": status == Some(200), "url": url, "status": status}));
    }
    let status = response?.status();
    if status != 200 {
        bail!("GET {url}: status {status}");
    }
    if !args.json {
        println!("ok: {url}");
    }
    Ok(())
}

/// Where a server listening on `addr` is reached from the same host.
fn probe_addr(addr: SocketAddr) -> SocketAddr {
    match addr.ip() {
        IpAddr::V4(ip) if ip.is_unspecified() => SocketAddr::new(Ipv4Addr::LOCALHOST.into(), addr.port()),
        IpAddr::V6(ip) if ip.is_unspecified() => SocketAddr::new(Ipv6Addr::LOCALHOST.into(), addr.port()),
        _ => addr,
    }
}
