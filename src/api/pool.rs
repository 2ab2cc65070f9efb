//! The bounded pool that runs decoding and encoding off the async runtime.
//!
//! A request takes a place before its body is read, so a refusal comes before a byte is read and
//! at most `workers + queue` bodies wait in memory. A photo is admitted by its expected wait
//! ([`EncodePool::admit_by_wait`]): the requests ahead of it times the measured service time (an
//! EWMA of recent jobs) must fit the wait budget, so the answer time stays bounded whatever the
//! client count and however slow the jobs get; the queue depth stays a hard cap on top. A refusal
//! is [`PoolError::Busy`] (the API answers 503 with Retry-After), never a growing queue.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

type Job = Box<dyn FnOnce() + Send>;

/// The automatic wait budget, in unloaded service times: admitted photos keep their answer time
/// within about this multiple of an unloaded one (issue 17's goal: p99 within 3x).
pub const AUTO_BUDGET_MULTIPLE: f64 = 3.0;

/// Weight of the newest sample in the service-time EWMA.
const EWMA_ALPHA: f64 = 0.2;
/// How fast the unloaded service time (the floor) follows a slower EWMA per sample: a lasting change
/// (a bigger gallery) is taken up over some 50 photos, a burst of contention is not.
const FLOOR_RISE: f64 = 0.02;

#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    #[error("the encoding queue is full")]
    Busy,
    #[error("the expected wait, {} ms, is over the budget of {} ms", .expected.as_millis(), .budget.as_millis())]
    WaitTooLong { expected: Duration, budget: Duration },
    #[error("the job panicked")]
    Panicked,
}

impl PoolError {
    /// Seconds a refused client should wait: until the queue ahead has drained to the budget.
    pub fn retry_after_s(&self) -> u64 {
        match self {
            Self::WaitTooLong { expected, budget } => {
                (expected.saturating_sub(*budget).as_secs_f64().ceil() as u64).max(1)
            }
            _ => 1,
        }
    }
}

/// The wait budget of a photo: fixed, or a multiple of the measured unloaded service time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum WaitBudget {
    Fixed(Duration),
    /// [`AUTO_BUDGET_MULTIPLE`] x the unloaded service time.
    Auto,
}

/// Measured service times: an EWMA of recent ones and a floor of it (the unloaded service time).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ServiceTime {
    /// Seconds; 0 until the first sample.
    pub ewma_s: f64,
    /// Seconds: follows the EWMA down at once and up slowly.
    pub floor_s: f64,
    pub samples: u64,
}

impl ServiceTime {
    pub fn record(&mut self, sample: Duration) {
        let s = sample.as_secs_f64();
        if self.samples == 0 {
            (self.ewma_s, self.floor_s) = (s, s);
        } else {
            self.ewma_s += EWMA_ALPHA * (s - self.ewma_s);
            self.floor_s = if self.ewma_s < self.floor_s {
                self.ewma_s
            } else {
                self.floor_s + FLOOR_RISE * (self.ewma_s - self.floor_s)
            };
        }
        self.samples += 1;
    }

    /// The budget in seconds, None before the first sample when it is automatic.
    pub fn budget_s(&self, budget: WaitBudget) -> Option<f64> {
        match budget {
            WaitBudget::Fixed(d) => Some(d.as_secs_f64()),
            WaitBudget::Auto => (self.samples > 0).then_some(AUTO_BUDGET_MULTIPLE * self.floor_s),
        }
    }
}

/// Whether a photo finds room with `ahead` requests admitted before it: always when a worker is free
/// (refusing then cannot help), else when its expected answer time (the rounds of work ahead of it
/// and its own, at the measured service time) fits the budget. With nothing measured yet, a fixed
/// budget admits (the depth still caps) and an automatic one only admits to free workers.
pub fn admits(ahead: usize, workers: usize, service: &ServiceTime, budget: WaitBudget) -> Result<(), PoolError> {
    let workers = workers.max(1);
    if ahead < workers {
        return Ok(());
    }
    if service.samples == 0 {
        return if matches!(budget, WaitBudget::Fixed(_)) { Ok(()) } else { Err(PoolError::Busy) };
    }
    let budget_s = service.budget_s(budget).unwrap_or(0.0);
    let expected_s = (ahead / workers + 1) as f64 * service.ewma_s;
    // A rounding margin: three 100 ms jobs fit a 300 ms budget.
    if expected_s <= budget_s * (1.0 + 1e-9) {
        return Ok(());
    }
    Err(PoolError::WaitTooLong {
        expected: Duration::from_secs_f64(expected_s),
        budget: Duration::from_secs_f64(budget_s),
    })
}

pub struct EncodePool {
    tx: SyncSender<Job>,
    /// Requests admitted: reading their body, queued or running.
    admitted: Arc<AtomicUsize>,
    capacity: usize,
    workers: usize,
    budget: WaitBudget,
    service: Mutex<ServiceTime>,
}

/// A place in the pool, taken before a request's body is read and held until its job has run, so
/// at most `capacity` bodies are in memory and a full pool refuses before reading a byte.
pub struct Admission {
    admitted: Arc<AtomicUsize>,
}

impl Drop for Admission {
    fn drop(&mut self) {
        self.admitted.fetch_sub(1, Ordering::SeqCst);
    }
}

impl EncodePool {
    /// `workers` threads and room for `queue` waiting jobs, photos admitted within an automatic budget.
    pub fn new(workers: usize, queue: usize) -> Self {
        Self::with_budget(workers, queue, WaitBudget::Auto)
    }

    /// `workers` threads, room for `queue` waiting jobs, photos admitted within `budget`.
    pub fn with_budget(workers: usize, queue: usize, budget: WaitBudget) -> Self {
        Self::spawn("encode", workers, queue, budget, 0)
    }

    /// A pool for work that must yield the CPU to photos (image renders): its threads run at OS
    /// niceness `nice` (Linux), so a flood of it slows photos little, and its places are its own.
    pub fn background(name: &'static str, workers: usize, queue: usize, nice: i32) -> Self {
        Self::spawn(name, workers, queue, WaitBudget::Auto, nice)
    }

    fn spawn(name: &'static str, workers: usize, queue: usize, budget: WaitBudget, nice: i32) -> Self {
        let workers = workers.max(1);
        let capacity = workers + queue;
        // Admission bounds what is sent, so the channel never refuses an admitted job.
        let (tx, rx) = sync_channel::<Job>(capacity);
        let rx = Arc::new(std::sync::Mutex::new(rx));
        for i in 0..workers {
            let rx = Arc::clone(&rx);
            std::thread::Builder::new()
                .name(format!("panoloc-{name}-{i}"))
                .spawn(move || {
                    if nice != 0 {
                        lower_this_threads_priority(nice);
                    }
                    loop {
                        // The lock is held only while waiting for the next job, never while running one.
                        let job = match rx.lock().map(|r| r.recv()) {
                            Ok(Ok(job)) => job,
                            _ => return,
                        };
                        job();
                    }
                })
                .expect("spawning an encode thread");
        }
        Self {
            tx,
            admitted: Arc::new(AtomicUsize::new(0)),
            capacity,
            workers,
            budget,
            service: Mutex::new(ServiceTime::default()),
        }
    }

    /// Takes a place, or fails at once when every place is taken (the hard cap; admin uploads).
    pub fn admit(&self) -> Result<Admission, PoolError> {
        let capacity = self.capacity;
        self.admitted
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| (n < capacity).then_some(n + 1))
            .map_err(|_| PoolError::Busy)?;
        Ok(Admission { admitted: Arc::clone(&self.admitted) })
    }

    /// Takes a place for a photo: within the hard cap, and only when its expected wait fits the budget.
    pub fn admit_by_wait(&self) -> Result<Admission, PoolError> {
        let service = self.service_time();
        let (capacity, workers, budget) = (self.capacity, self.workers, self.budget);
        let mut refused = PoolError::Busy;
        self.admitted
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                if n >= capacity {
                    refused = PoolError::Busy;
                    return None;
                }
                match admits(n, workers, &service, budget) {
                    Ok(()) => Some(n + 1),
                    Err(e) => {
                        refused = e;
                        None
                    }
                }
            })
            .map_err(|_| refused)?;
        Ok(Admission { admitted: Arc::clone(&self.admitted) })
    }

    /// Whether [`EncodePool::admit_by_wait`] would admit a photo now, without taking a place: a
    /// photo whose body is still to be read is refused at once when the answer is no.
    pub fn would_admit_by_wait(&self) -> Result<(), PoolError> {
        let n = self.admitted.load(Ordering::SeqCst);
        if n >= self.capacity {
            return Err(PoolError::Busy);
        }
        admits(n, self.workers, &self.service_time(), self.budget)
    }

    /// Records how long a photo's job took (what admission by wait measures).
    pub fn record_service(&self, took: Duration) {
        self.service.lock().expect("service time lock").record(took);
    }

    pub fn service_time(&self) -> ServiceTime {
        *self.service.lock().expect("service time lock")
    }

    /// The wait budget now, seconds (None: automatic and nothing measured yet).
    pub fn budget_s(&self) -> Option<f64> {
        self.service_time().budget_s(self.budget)
    }

    /// Runs `f` on a pool thread; fails at once when the queue is full.
    pub async fn run<T: Send + 'static>(&self, f: impl FnOnce() -> T + Send + 'static) -> Result<T, PoolError> {
        let admission = self.admit()?;
        self.run_admitted(admission, f).await
    }

    /// Runs `f` on a pool thread in the place `admission` holds (given back when `f` has run).
    pub async fn run_admitted<T: Send + 'static>(
        &self,
        admission: Admission,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, PoolError> {
        let (done, result) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move || {
            let outcome = catch_unwind(AssertUnwindSafe(f));
            drop(admission);
            let _ = done.send(outcome);
        });
        match self.tx.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => return Err(PoolError::Busy),
        }
        match result.await {
            Ok(Ok(value)) => Ok(value),
            _ => Err(PoolError::Panicked),
        }
    }

    /// Requests admitted now (reading their body, queued or running).
    pub fn depth(&self) -> usize {
        self.admitted.load(Ordering::SeqCst)
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

/// Starts the compute pools that encoding fans out to (candle's, rayon's global one) from the
/// calling thread. Call it before the runtime starts: threads inherit their creator's niceness, and
/// these must have the encode pool's, not the runtime's ([`super::RUNTIME_NICENESS`]).
pub fn start_compute_pools() {
    let _ = candle_core::utils::barrier_pool();
    candle_core::utils::with_threadpool(|| ());
    let _ = rayon::current_num_threads();
}

/// Sets the calling thread's niceness (Linux: `setpriority` on a thread id affects that thread
/// alone); elsewhere, or when refused, the thread keeps its priority.
pub fn lower_this_threads_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: plain syscalls on the calling thread's own id.
        let done = unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, nice) };
        if done != 0 {
            tracing::warn!(nice, error = %std::io::Error::last_os_error(), "could not lower a thread's priority");
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// The niceness of the calling thread (Linux), for tests.
#[cfg(all(test, target_os = "linux"))]
fn this_threads_niceness() -> i32 {
    // SAFETY: as above; errno is cleared first because -1 is a valid niceness.
    unsafe {
        *libc::__errno_location() = 0;
        libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Barrier;

    #[tokio::test]
    async fn refuses_at_once_when_full_and_recovers() {
        let pool = Arc::new(EncodePool::new(1, 1));
        let gate = Arc::new(Barrier::new(2));
        // One job runs (blocked on the gate), one waits in the queue: the pool is full.
        let running = {
            let (pool, gate) = (Arc::clone(&pool), Arc::clone(&gate));
            tokio::spawn(async move { pool.run(move || gate.wait()).await.map(|_| ()) })
        };
        while pool.depth() < 1 {
            tokio::task::yield_now().await;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
        let queued = {
            let pool = Arc::clone(&pool);
            tokio::spawn(async move { pool.run(|| 2).await })
        };
        while pool.depth() < 2 {
            tokio::task::yield_now().await;
        }
        assert!(matches!(pool.run(|| 3).await, Err(PoolError::Busy)));
        gate.wait();
        running.await.unwrap().unwrap();
        assert_eq!(queued.await.unwrap().unwrap(), 2);
        assert_eq!(pool.run(|| 4).await.unwrap(), 4);
        assert_eq!(pool.depth(), 0);
    }

    #[tokio::test]
    async fn an_admission_holds_its_place_until_its_job_has_run() {
        let pool = EncodePool::new(1, 0);
        let admission = pool.admit().unwrap();
        assert!(matches!(pool.admit(), Err(PoolError::Busy)), "one place, taken");
        assert!(matches!(pool.run(|| 1).await, Err(PoolError::Busy)));
        assert_eq!(pool.run_admitted(admission, || 2).await.unwrap(), 2);
        assert_eq!(pool.depth(), 0);
        drop(pool.admit().unwrap());
        assert_eq!(pool.run(|| 3).await.unwrap(), 3);
    }

    #[cfg(target_os = "linux")]
    #[tokio::test]
    async fn a_background_pool_runs_its_jobs_at_the_niceness_asked_and_has_its_own_places() {
        let photos = EncodePool::new(1, 0);
        let renders = EncodePool::background("render", 1, 0, 10);
        let base = this_threads_niceness();
        assert_eq!(renders.run(this_threads_niceness).await.unwrap(), (base + 10).min(19));
        assert_eq!(photos.run(this_threads_niceness).await.unwrap(), base);
        let held = renders.admit().unwrap();
        assert!(matches!(renders.admit(), Err(PoolError::Busy)));
        assert_eq!(photos.depth(), 0, "a render's place is not a photo's");
        drop(held);
    }

    #[tokio::test]
    async fn a_panicking_job_is_an_error_not_a_dead_pool() {
        let pool = EncodePool::new(1, 1);
        assert!(matches!(pool.run(|| panic!("boom")).await, Err(PoolError::Panicked)));
        assert_eq!(pool.run(|| 5).await.unwrap(), 5);
    }

    fn measured(ms: u64) -> ServiceTime {
        let mut service = ServiceTime::default();
        service.record(Duration::from_millis(ms));
        service
    }

    #[test]
    fn the_ewma_follows_samples_and_the_floor_rises_slowly() {
        let mut service = measured(100);
        assert_eq!((service.ewma_s, service.floor_s), (0.1, 0.1));
        service.record(Duration::from_millis(200));
        assert!((service.ewma_s - 0.12).abs() < 1e-9, "{service:?}");
        // The floor moves 2 % of the way up per sample, and down at once.
        assert!((service.floor_s - (0.1 + 0.02 * 0.02)).abs() < 1e-9, "{service:?}");
        for _ in 0..30 {
            service.record(Duration::from_millis(50));
        }
        assert!((service.ewma_s - 0.05).abs() < 1e-3, "{service:?}");
        assert!((service.floor_s - service.ewma_s).abs() < 1e-12, "{service:?}");
    }

    #[test]
    fn a_photo_is_admitted_while_its_expected_wait_fits_the_budget() {
        let service = measured(100);
        let budget = WaitBudget::Fixed(Duration::from_millis(300));
        // One worker: answer times 100, 200, 300 ms fit; 400 ms does not.
        for ahead in 0..3 {
            assert!(admits(ahead, 1, &service, budget).is_ok(), "{ahead} ahead");
        }
        match admits(3, 1, &service, budget) {
            Err(PoolError::WaitTooLong { expected, budget }) => {
                assert_eq!((expected.as_millis(), budget.as_millis()), (400, 300));
            }
            other => panic!("{other:?}"),
        }
        // Two workers take two at a time.
        assert!(admits(5, 2, &service, budget).is_ok());
        assert!(admits(6, 2, &service, budget).is_err());
        // A free worker always admits, even when one job alone is over the budget.
        let tiny = WaitBudget::Fixed(Duration::from_millis(10));
        assert!(admits(0, 1, &service, tiny).is_ok());
        assert!(admits(1, 1, &service, tiny).is_err());
    }

    #[test]
    fn the_automatic_budget_is_three_unloaded_service_times_and_sheds_when_jobs_slow_down() {
        let mut service = measured(100);
        assert!((service.budget_s(WaitBudget::Auto).unwrap() - 0.3).abs() < 1e-9);
        assert!(admits(2, 1, &service, WaitBudget::Auto).is_ok());
        assert!(admits(3, 1, &service, WaitBudget::Auto).is_err());
        // Jobs twice as slow (contention): the budget stays near 300 ms, so none may wait behind one.
        for _ in 0..10 {
            service.record(Duration::from_millis(200));
        }
        assert!(service.ewma_s > 0.18 && service.floor_s < 0.12, "{service:?}");
        assert!(admits(0, 1, &service, WaitBudget::Auto).is_ok());
        assert!(admits(1, 1, &service, WaitBudget::Auto).is_err());
    }

    #[test]
    fn before_any_measurement_an_automatic_budget_admits_only_free_workers() {
        let none = ServiceTime::default();
        assert_eq!(none.budget_s(WaitBudget::Auto), None);
        assert!(admits(1, 2, &none, WaitBudget::Auto).is_ok());
        assert!(matches!(admits(2, 2, &none, WaitBudget::Auto), Err(PoolError::Busy)));
        assert!(admits(9, 2, &none, WaitBudget::Fixed(Duration::from_millis(1))).is_ok());
    }

    #[test]
    fn retry_after_covers_the_wait_over_the_budget() {
        let e = PoolError::WaitTooLong { expected: Duration::from_millis(2500), budget: Duration::from_millis(300) };
        assert_eq!(e.retry_after_s(), 3);
        let e = PoolError::WaitTooLong { expected: Duration::from_millis(400), budget: Duration::from_millis(300) };
        assert_eq!(e.retry_after_s(), 1);
        assert_eq!(PoolError::Busy.retry_after_s(), 1);
    }

    #[tokio::test]
    async fn admission_by_wait_counts_the_places_taken_and_keeps_the_depth_as_a_hard_cap() {
        let pool = EncodePool::with_budget(1, 16, WaitBudget::Fixed(Duration::from_millis(250)));
        pool.record_service(Duration::from_millis(100));
        let held: Vec<Admission> = (0..2).map(|_| pool.admit_by_wait().unwrap()).collect();
        assert!(matches!(pool.admit_by_wait(), Err(PoolError::WaitTooLong { .. })), "a third would wait 300 ms");
        // Admin uploads take places by depth only, and they count ahead of photos.
        drop(held);
        let admin: Vec<Admission> = (0..17).map(|_| pool.admit().unwrap()).collect();
        assert!(matches!(pool.admit(), Err(PoolError::Busy)));
        assert!(matches!(pool.admit_by_wait(), Err(PoolError::Busy)));
        drop(admin);
        // A huge budget is still capped by the depth.
        let pool = EncodePool::with_budget(1, 2, WaitBudget::Fixed(Duration::from_secs(3600)));
        pool.record_service(Duration::from_millis(1));
        let held: Vec<Admission> = (0..3).map(|_| pool.admit_by_wait().unwrap()).collect();
        assert!(matches!(pool.admit_by_wait(), Err(PoolError::Busy)));
        drop(held);
        assert_eq!(pool.depth(), 0);
        assert_eq!(pool.run_admitted(pool.admit_by_wait().unwrap(), || 7).await.unwrap(), 7);
    }
}
