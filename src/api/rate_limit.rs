//! Per-client rate limiting of `POST /v1/localize` (governor's GCRA, keyed by the client's IP: the
//! peer's, or behind a trusted reverse proxy the one `X-Forwarded-For` names).
//!
//! Off by default: phones behind a carrier's NAT, or every client behind a reverse proxy, share an
//! address, so a per-address limit would throttle many people together, and admission by expected
//! wait (`pool`) already keeps the server's latency bounded. Turn it on for a public endpoint
//! reached directly (`--rate-limit-per-minute`).

use std::net::IpAddr;
use std::num::NonZeroU32;
use std::sync::atomic::{AtomicU64, Ordering};

use axum::http::{HeaderMap, StatusCode};
use governor::clock::Clock;
use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};

use super::error::ApiError;

/// The client a request comes from: the peer, unless the peer is a trusted proxy; then the last
/// `X-Forwarded-For` address that is not one (proxies append the address they saw, so the entries
/// left of the first untrusted one are the client's own claims and are not believed).
pub fn client_ip(peer: IpAddr, headers: &HeaderMap, trusted_proxies: &[IpAddr]) -> IpAddr {
    if !trusted_proxies.contains(&peer) {
        return peer;
    }
    let forwarded = headers
        .get_all("x-forwarded-for")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(|a| a.trim().parse::<IpAddr>())
        .collect::<Vec<_>>();
    for address in forwarded.iter().rev() {
        match address {
            Ok(ip) if trusted_proxies.contains(ip) => continue,
            Ok(ip) => return *ip,
            // An entry the proxy did not write: nothing left of it can be trusted.
            Err(_) => break,
        }
    }
    peer
}

/// Checks between two purges of clients whose bucket is full again (bounds the map's memory).
const PURGE_EVERY: u64 = 4096;

pub struct ClientLimiter {
    limiter: DefaultKeyedRateLimiter<IpAddr>,
    checks: AtomicU64,
}

impl ClientLimiter {
    /// `per_minute` requests a minute per client address, up to `burst` at once; None when
    /// `per_minute` is 0 (off).
    pub fn new(per_minute: u32, burst: u32) -> Option<Self> {
        let per_minute = NonZeroU32::new(per_minute)?;
        let burst = NonZeroU32::new(burst.max(1)).expect("at least 1");
        let quota = Quota::per_minute(per_minute).allow_burst(burst);
        Some(Self { limiter: RateLimiter::keyed(quota), checks: AtomicU64::new(0) })
    }

    /// Ok, or 429 `rate_limited` with the seconds until this client may send again.
    pub fn check(&self, client: IpAddr) -> Result<(), ApiError> {
        if self.checks.fetch_add(1, Ordering::Relaxed) % PURGE_EVERY == PURGE_EVERY - 1 {
            self.limiter.retain_recent();
            self.limiter.shrink_to_fit();
        }
        self.limiter.check_key(&client).map_err(|not_until| {
            let wait = not_until.wait_time_from(self.limiter.clock().now());
            let seconds = (wait.as_secs_f64().ceil() as u64).max(1);
            let mut e = ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                "rate_limited",
                format!("too many requests from this client; retry in {seconds} s"),
            );
            e.retry_after = Some(seconds);
            e
        })
    }

    /// Client addresses tracked now.
    pub fn clients(&self) -> usize {
        self.limiter.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forwarded_for_is_believed_only_from_a_trusted_proxy() {
        let proxy: IpAddr = "10.0.0.9".parse().unwrap();
        let peer: IpAddr = "203.0.113.5".parse().unwrap();
        let mut headers = HeaderMap::new();
        headers.insert("x-forwarded-for", "1.2.3.4, 198.51.100.7".parse().unwrap());
        assert_eq!(client_ip(peer, &headers, &[]), peer, "off by default");
        assert_eq!(client_ip(peer, &headers, &[proxy]), peer, "the peer is no proxy");
        assert_eq!(client_ip(proxy, &headers, &[proxy]), "198.51.100.7".parse::<IpAddr>().unwrap());
        // A chain of trusted proxies: the address the first of them saw.
        headers.insert("x-forwarded-for", "1.2.3.4, 198.51.100.7, 10.0.0.8".parse().unwrap());
        let chain: [IpAddr; 2] = [proxy, "10.0.0.8".parse().unwrap()];
        assert_eq!(client_ip(proxy, &headers, &chain), "198.51.100.7".parse::<IpAddr>().unwrap());
        headers.insert("x-forwarded-for", "garbage".parse().unwrap());
        assert_eq!(client_ip(proxy, &headers, &[proxy]), proxy);
    }

    #[test]
    fn off_at_zero() {
        assert!(ClientLimiter::new(0, 5).is_none());
    }

    #[test]
    fn a_client_past_its_burst_gets_429_with_retry_after_and_others_do_not() {
        let limiter = ClientLimiter::new(60, 3).unwrap();
        let (a, b): (IpAddr, IpAddr) = ("10.0.0.1".parse().unwrap(), "10.0.0.2".parse().unwrap());
        for _ in 0..3 {
            limiter.check(a).unwrap();
        }
        let e = limiter.check(a).unwrap_err();
        assert_eq!((e.status, e.code), (StatusCode::TOO_MANY_REQUESTS, "rate_limited"));
        // One a second: the next place comes within a second.
        assert_eq!(e.retry_after, Some(1));
        limiter.check(b).unwrap();
        assert_eq!(limiter.clients(), 2);
    }

    #[test]
    fn a_slow_quota_names_a_longer_wait() {
        let limiter = ClientLimiter::new(2, 1).unwrap();
        let a: IpAddr = "::1".parse().unwrap();
        limiter.check(a).unwrap();
        let e = limiter.check(a).unwrap_err();
        let wait = e.retry_after.unwrap();
        assert!((29..=30).contains(&wait), "{wait}");
    }
}
