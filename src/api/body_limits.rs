//! What a request body may cost while it arrives: a deadline, a minimum pace after a grace period,
//! and its bytes charged against one budget that every body in memory shares.
//!
//! Why: a photo's body is read before the photo takes a place in the encode pool, so a client that
//! trickles its body holds only its connection and the bytes it has sent, never a place others need.
//! These limits bound what it holds: a body slower than the pace is cut once the grace is over, and
//! all bodies together never hold more than the budget (past it a body is cut with 503).

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::Duration;

use http_body::{Body as HttpBody, Frame, SizeHint};
use hyper::body::Incoming;
use tokio::time::{Instant, Sleep};

/// How a body may arrive (from [`super::ServeConfig`]).
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    /// The whole body must arrive within this of its head.
    pub timeout: Duration,
    /// Bytes a second the body must average once `grace` has passed (0: no pace).
    pub min_rate: u64,
    /// How long a body may lag behind the pace at its start (a phone's radio waking, TCP slow start).
    pub grace: Duration,
}

/// Why a body was cut short.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BodyCut {
    /// It did not arrive within the body read timeout.
    TimedOut,
    /// It fell behind the minimum pace after the grace.
    TooSlow,
    /// The bodies in memory would have passed the budget.
    OverBudget,
}

/// Set on a request whose body was cut, so the answer can say why (and close the connection).
#[derive(Clone, Default)]
pub struct BodyCutFlag(Arc<AtomicU8>);

impl BodyCutFlag {
    pub fn get(&self) -> Option<BodyCut> {
        match self.0.load(Ordering::SeqCst) {
            1 => Some(BodyCut::TimedOut),
            2 => Some(BodyCut::TooSlow),
            3 => Some(BodyCut::OverBudget),
            _ => None,
        }
    }

    fn set(&self, cut: BodyCut) {
        let code = match cut {
            BodyCut::TimedOut => 1,
            BodyCut::TooSlow => 2,
            BodyCut::OverBudget => 3,
        };
        // The first cause stands.
        let _ = self.0.compare_exchange(0, code, Ordering::SeqCst, Ordering::SeqCst);
    }
}

/// Bytes of request bodies received and not yet given back, across all requests.
#[derive(Debug)]
pub struct BodyMemory {
    limit: usize,
    used: AtomicUsize,
}

impl BodyMemory {
    pub fn new(limit: usize) -> Arc<Self> {
        Arc::new(Self { limit, used: AtomicUsize::new(0) })
    }

    pub fn used(&self) -> usize {
        self.used.load(Ordering::SeqCst)
    }

    pub fn limit(&self) -> usize {
        self.limit
    }
}

/// One request's bytes against [`BodyMemory`], given back when the request is done (its handler
/// holds what it read until then).
#[derive(Debug)]
pub struct BodyCharge {
    memory: Arc<BodyMemory>,
    held: AtomicUsize,
}

impl BodyCharge {
    pub fn new(memory: &Arc<BodyMemory>) -> Arc<Self> {
        Arc::new(Self { memory: Arc::clone(memory), held: AtomicUsize::new(0) })
    }

    /// Charges `bytes`, or false (nothing charged) when the budget has no room for them.
    fn add(&self, bytes: usize) -> bool {
        let limit = self.memory.limit;
        let taken = self
            .memory
            .used
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |used| {
                used.checked_add(bytes).filter(|&total| total <= limit)
            })
            .is_ok();
        if taken {
            self.held.fetch_add(bytes, Ordering::SeqCst);
        }
        taken
    }
}

impl Drop for BodyCharge {
    fn drop(&mut self) {
        self.memory.used.fetch_sub(*self.held.get_mut(), Ordering::SeqCst);
    }
}

/// A body still arriving, counted on its connection until it ends or is dropped (a connection
/// waiting on a body is one that waits on its client).
pub struct Arriving(Arc<AtomicUsize>);

impl Arriving {
    pub fn begin(count: &Arc<AtomicUsize>) -> Self {
        count.fetch_add(1, Ordering::SeqCst);
        Self(Arc::clone(count))
    }
}

impl Drop for Arriving {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

#[derive(Debug, thiserror::Error)]
#[error("the request body was cut: {0:?}")]
pub struct BodyCutError(pub BodyCut);

/// A request body that fails once it breaks one of its [`BodyLimits`] or the memory budget, and
/// says which through its [`BodyCutFlag`].
pub struct GuardedBody {
    inner: Incoming,
    limits: BodyLimits,
    started: Instant,
    received: u64,
    deadline: Pin<Box<Sleep>>,
    /// When the bytes so far stop covering the pace.
    behind_pace: Pin<Box<Sleep>>,
    flag: BodyCutFlag,
    charge: Arc<BodyCharge>,
    /// Dropped when the body has ended.
    arriving: Option<Arriving>,
}

impl GuardedBody {
    pub fn new(
        inner: Incoming,
        limits: BodyLimits,
        flag: BodyCutFlag,
        charge: Arc<BodyCharge>,
        arriving: Option<Arriving>,
    ) -> Self {
        let started = Instant::now();
        let mut body = Self {
            inner,
            limits,
            started,
            received: 0,
            deadline: Box::pin(tokio::time::sleep(limits.timeout)),
            behind_pace: Box::pin(tokio::time::sleep(limits.grace)),
            flag,
            charge,
            arriving,
        };
        body.reset_pace();
        body
    }

    /// The pace is met until `grace + received / min_rate` after the head.
    fn reset_pace(&mut self) {
        if self.limits.min_rate == 0 {
            return;
        }
        let covered = Duration::from_secs_f64(self.received as f64 / self.limits.min_rate as f64);
        let at = self.started + self.limits.grace.saturating_add(covered);
        self.behind_pace.as_mut().reset(at);
    }

    fn cut(&mut self, cut: BodyCut) -> Poll<Option<Result<Frame<hyper::body::Bytes>, BoxError>>> {
        self.flag.set(cut);
        self.arriving = None;
        Poll::Ready(Some(Err(Box::new(BodyCutError(cut)))))
    }
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

impl HttpBody for GuardedBody {
    type Data = hyper::body::Bytes;
    type Error = BoxError;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Self::Data>, BoxError>>> {
        let this = &mut *self;
        if let Some(cut) = this.flag.get() {
            return this.cut(cut);
        }
        if let Poll::Ready(frame) = Pin::new(&mut this.inner).poll_frame(cx) {
            if let Some(Ok(data)) = frame.as_ref().map(|f| f.as_ref().map(Frame::data_ref)) {
                let n = data.map_or(0, |d| d.len());
                if !this.charge.add(n) {
                    return this.cut(BodyCut::OverBudget);
                }
                this.received += n as u64;
                this.reset_pace();
            }
            if !matches!(frame, Some(Ok(_))) || this.inner.is_end_stream() {
                this.arriving = None;
            }
            return Poll::Ready(frame.map(|f| f.map_err(Into::into)));
        }
        if this.deadline.as_mut().poll(cx).is_ready() {
            return this.cut(BodyCut::TimedOut);
        }
        if this.limits.min_rate > 0 && this.behind_pace.as_mut().poll(cx).is_ready() {
            return this.cut(BodyCut::TooSlow);
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charges_fit_the_budget_and_are_given_back_when_dropped() {
        let memory = BodyMemory::new(100);
        let a = BodyCharge::new(&memory);
        let b = BodyCharge::new(&memory);
        assert!(a.add(60));
        assert!(!b.add(41), "past the budget");
        assert!(b.add(40));
        assert_eq!(memory.used(), 100);
        drop(a);
        assert_eq!(memory.used(), 40);
        assert!(BodyCharge::new(&memory).add(60));
        drop(b);
        assert_eq!(memory.used(), 0, "every charge was given back");
    }

    #[test]
    fn the_first_cut_stands() {
        let flag = BodyCutFlag::default();
        assert_eq!(flag.get(), None);
        flag.set(BodyCut::TooSlow);
        flag.set(BodyCut::TimedOut);
        assert_eq!(flag.get(), Some(BodyCut::TooSlow));
    }
}
