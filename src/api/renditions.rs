//! What the image route serves besides the stored file, and how it is kept: renditions named from
//! a small fixed set (so no query string multiplies the work), a bytes-bounded LRU of the rendered
//! JPEGs, and the validators (strong ETags) clients revalidate with.

use std::collections::{BTreeMap, HashMap};
use std::future::Future;
use std::sync::{Arc, Mutex, Weak};

use axum::body::Bytes;

/// The widths a downscaled rendition may have. `max_width` means "at most", so it is rounded down
/// to one of these (at worst to 2/3 of what was asked): every `max_width` from 16 to 8192 is one
/// of 19 renditions of a panorama or window, not 8177.
pub const WIDTHS: [u32; 19] =
    [16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512, 768, 1024, 1536, 2048, 3072, 4096, 6144, 8192];

/// The bytes of rendered JPEGs kept (all panoramas together).
pub const CACHE_BYTES: usize = 64 << 20;

/// Renders that may wait for a render thread; past them the image route answers 503 (the web page
/// asks again). A result page asks for ten at once (thumbnails and window views), so the queue
/// holds more than a page. A waiting render holds no image: it reads the image once it runs.
pub const RENDER_QUEUE: usize = 16;

/// OS niceness of the render threads: a flood of renders leaves the CPU to photos, and to the
/// requests the runtime handles (at `api::RUNTIME_NICENESS`).
pub const RENDER_NICENESS: i32 = 15;

/// The largest width of [`WIDTHS`] that is at most `max_width` (the smallest below it).
pub fn rounded_width(max_width: u32) -> u32 {
    WIDTHS.iter().rev().copied().find(|&w| w <= max_width).unwrap_or(WIDTHS[0])
}

/// One way of serving a stored image: as it is, downscaled, or one window's view (downscaled or not).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Rendition {
    pub window: Option<u32>,
    /// One of [`WIDTHS`].
    pub width: Option<u32>,
}

impl Rendition {
    /// What a request asks of a panorama `panorama_width` wide: a `max_width` it already fits
    /// serves the stored file; a smaller one is rounded down to one of [`WIDTHS`].
    pub fn asked(window: Option<u32>, max_width: Option<u32>, panorama_width: u32) -> Self {
        let width = match (window, max_width) {
            (None, Some(w)) if w >= panorama_width => None,
            (_, w) => w.map(rounded_width),
        };
        Self { window, width }
    }

    /// The stored file as it is.
    pub fn is_stored_file(&self) -> bool {
        self.window.is_none() && self.width.is_none()
    }

    /// The strong ETag of this rendition of the image whose sha256 is `image_sha256`: stored images
    /// never change under their hash, and a rendition is a function of the image and its key.
    pub fn etag(&self, image_sha256: &str) -> String {
        let mut tag = format!("\"{image_sha256}");
        if let Some(k) = self.window {
            tag.push_str(&format!("-k{k}"));
        }
        if let Some(w) = self.width {
            tag.push_str(&format!("-w{w}"));
        }
        tag.push('"');
        tag
    }
}

/// Whether an `If-None-Match` value names `etag` (RFC 9110: `*`, or a list compared weakly).
pub fn if_none_match_names(header: &str, etag: &str) -> bool {
    let bare = |tag: &str| tag.trim().trim_start_matches("W/").to_string();
    header.trim() == "*" || header.split(',').any(|tag| bare(tag) == etag)
}

/// Rendered JPEGs by ETag, the least recently used dropped first once `budget` bytes are held.
/// One render of an ETag at a time: a flood of one window would otherwise fill the render queue
/// with copies of one render, each decoding the whole panorama.
pub struct RenderCache {
    budget: usize,
    inner: Mutex<Lru>,
    /// ETag -> the turn its render holds; alive while a request renders or waits for it.
    turns: Mutex<HashMap<String, Weak<tokio::sync::Mutex<()>>>>,
}

#[derive(Default)]
struct Lru {
    /// ETag -> (JPEG, its last use).
    entries: HashMap<String, (Bytes, u64)>,
    /// Last use -> ETag, oldest first.
    by_use: BTreeMap<u64, String>,
    bytes: usize,
    clock: u64,
}

impl RenderCache {
    pub fn new(budget: usize) -> Self {
        Self { budget, inner: Mutex::new(Lru::default()), turns: Mutex::default() }
    }

    /// The cached JPEG of `etag`, or `render`'s, kept. Requests for an ETag being rendered wait for
    /// that render and take its result from the cache; they render again only if it failed or was
    /// too large to keep.
    pub async fn get_or_render<E, F, Fut>(&self, etag: &str, render: F) -> Result<Bytes, E>
    where
        F: FnOnce() -> Fut,
        Fut: Future<Output = Result<Bytes, E>>,
    {
        if let Some(jpeg) = self.get(etag) {
            return Ok(jpeg);
        }
        let turn = self.turn(etag);
        let _held = turn.lock().await;
        if let Some(jpeg) = self.get(etag) {
            return Ok(jpeg);
        }
        let jpeg = render().await?;
        self.insert(etag, jpeg.clone());
        Ok(jpeg)
    }

    fn turn(&self, etag: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut turns = self.turns.lock().expect("render turns lock");
        // Entries are as many as the renders requested and not yet done, so the sweep is short.
        turns.retain(|_, turn| turn.strong_count() > 0);
        if let Some(turn) = turns.get(etag).and_then(Weak::upgrade) {
            return turn;
        }
        let turn = Arc::new(tokio::sync::Mutex::new(()));
        turns.insert(etag.to_string(), Arc::downgrade(&turn));
        turn
    }

    pub fn get(&self, etag: &str) -> Option<Bytes> {
        let mut lru = self.inner.lock().expect("render cache lock");
        let lru = &mut *lru;
        lru.clock += 1;
        let (jpeg, used) = lru.entries.get_mut(etag)?;
        lru.by_use.remove(used);
        *used = lru.clock;
        lru.by_use.insert(lru.clock, etag.to_string());
        Some(jpeg.clone())
    }

    /// Keeps `jpeg` unless it alone would take over a quarter of the budget.
    pub fn insert(&self, etag: &str, jpeg: Bytes) {
        if jpeg.len() > self.budget / 4 {
            return;
        }
        let mut lru = self.inner.lock().expect("render cache lock");
        let lru = &mut *lru;
        lru.clock += 1;
        if let Some((old, used)) = lru.entries.insert(etag.to_string(), (jpeg.clone(), lru.clock)) {
            lru.by_use.remove(&used);
            lru.bytes -= old.len();
        }
        lru.by_use.insert(lru.clock, etag.to_string());
        lru.bytes += jpeg.len();
        while lru.bytes > self.budget {
            let Some((_, oldest)) = lru.by_use.pop_first() else { break };
            if let Some((dropped, _)) = lru.entries.remove(&oldest) {
                lru.bytes -= dropped.len();
            }
        }
    }

    /// Bytes held now.
    pub fn bytes(&self) -> usize {
        self.inner.lock().expect("render cache lock").bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_max_width_rounds_down_to_one_of_few_widths() {
        let mut seen = std::collections::HashSet::new();
        for w in 16..=8192 {
            let r = rounded_width(w);
            assert!(r <= w && r * 3 >= w * 2 - 2, "{w} -> {r}");
            seen.insert(r);
        }
        assert_eq!(seen.len(), WIDTHS.len());
        assert_eq!((rounded_width(1000), rounded_width(1024), rounded_width(16)), (768, 1024, 16));
    }

    #[test]
    fn a_width_the_panorama_fits_is_the_stored_file_and_etags_name_the_rendition() {
        assert!(Rendition::asked(None, Some(6000), 5760).is_stored_file());
        assert!(Rendition::asked(None, None, 5760).is_stored_file());
        let thumb = Rendition::asked(None, Some(1000), 5760);
        assert_eq!(thumb, Rendition::asked(None, Some(800), 5760));
        assert_eq!(thumb.etag("ab"), "\"ab-w768\"");
        // A window's view is never the stored file, whatever the width asked.
        assert_eq!(Rendition::asked(Some(3), Some(9000), 5760).etag("ab"), "\"ab-k3-w8192\"");
        assert_eq!(Rendition::asked(Some(3), None, 5760).etag("ab"), "\"ab-k3\"");
        assert_eq!(Rendition::asked(None, None, 5760).etag("ab"), "\"ab\"");
    }

    #[test]
    fn if_none_match_takes_lists_weak_tags_and_a_star() {
        let tag = "\"ab-w768\"";
        assert!(if_none_match_names(tag, tag));
        assert!(if_none_match_names("\"x\", W/\"ab-w768\"", tag));
        assert!(if_none_match_names("*", tag));
        assert!(!if_none_match_names("\"ab\"", tag));
        assert!(!if_none_match_names("", tag));
    }

    #[test]
    fn the_cache_keeps_its_byte_budget_and_drops_the_least_recently_used() {
        let cache = RenderCache::new(400);
        let jpeg = |n: usize| Bytes::from(vec![0u8; n]);
        cache.insert("a", jpeg(100));
        cache.insert("b", jpeg(100));
        cache.insert("c", jpeg(100));
        assert!(cache.get("a").is_some(), "a is now the most recent");
        cache.insert("d", jpeg(100));
        cache.insert("e", jpeg(100));
        assert!(cache.bytes() <= 400);
        assert!(cache.get("b").is_none(), "b was the least recently used");
        for kept in ["a", "c", "d", "e"] {
            assert!(cache.get(kept).is_some(), "{kept}");
        }
        cache.insert("a", jpeg(50));
        assert_eq!(cache.bytes(), 350, "a replaced, not counted twice");
        cache.insert("huge", jpeg(101));
        assert!(cache.get("huge").is_none(), "over a quarter of the budget: not kept");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn concurrent_requests_for_one_rendition_render_it_once() {
        let cache = Arc::new(RenderCache::new(1 << 20));
        let renders = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let request = |etag: &'static str| {
            let (cache, renders) = (Arc::clone(&cache), Arc::clone(&renders));
            tokio::spawn(async move {
                cache
                    .get_or_render(etag, || async {
                        renders.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                        Ok::<_, ()>(Bytes::from(etag.as_bytes().to_vec()))
                    })
                    .await
            })
        };
        let asked: Vec<_> = (0..20).map(|i| request(if i % 2 == 0 { "a" } else { "b" })).collect();
        for (i, answer) in asked.into_iter().enumerate() {
            let want = if i % 2 == 0 { "a" } else { "b" };
            assert_eq!(answer.await.unwrap().unwrap(), Bytes::from(want));
        }
        assert_eq!(renders.load(std::sync::atomic::Ordering::SeqCst), 2, "one render per ETag");
        assert!(cache.turns.lock().unwrap().values().all(|t| t.strong_count() == 0), "turns are let go");
    }
}
