//! Loading the service: the store opened, its encoder loaded, its calibration read.
//!
//! A node over a database may start while the database is down (a host rebooted before its
//! database, a failover in progress, a Compose file started all at once): rather than exit, and
//! leave a supervisor to restart it in a loop, it keeps its port open, answers 503
//! `store_unavailable` (readiness included, so a load balancer sends it nothing), and retries
//! loading until the database answers. Only "out of reach" is waited out: a wrong URL, a database
//! with no gallery or a gallery built for another encoder is an error at once, as before.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::Context;
use candle_core::Device;
use tokio::sync::Notify;

use super::{AppState, ServeConfig, Service, store};
use crate::encoder::{Encoder, EncoderConfig};
use crate::gallery::{Access, Gallery, LocalFeatureView, Store};
use crate::pgstore::is_unavailable;
use crate::weights;

/// The first pause between attempts to reach the database; it doubles up to [`MAX_PAUSE`]. Each
/// attempt itself waits up to the pool's acquire timeout (5 s) for a connection.
const FIRST_PAUSE: Duration = Duration::from_millis(250);
/// Short, so a node is ready within seconds of its database coming back.
const MAX_PAUSE: Duration = Duration::from_secs(2);

/// The loaded service, once the store can be reached; None when the server was stopped first.
pub(super) async fn load_when_reachable(
    state: &Arc<AppState>,
    stop: &mut tokio::sync::watch::Receiver<bool>,
) -> anyhow::Result<Option<Service>> {
    let mut pause = FIRST_PAUSE;
    let mut attempts = 0u32;
    loop {
        match load(&state.config).await {
            Ok(service) => {
                if attempts > 0 {
                    tracing::info!(attempts, "the database answers: loaded");
                }
                state.waiting_for_store.store(false, Ordering::Relaxed);
                return Ok(Some(service));
            }
            Err(err) if state.config.database_url.is_some() && is_unavailable(&err) => {
                attempts += 1;
                state.waiting_for_store.store(true, Ordering::Relaxed);
                tracing::warn!(
                    error = %format!("{err:#}"),
                    attempts,
                    retry_ms = pause.as_millis() as u64,
                    "the database cannot be reached; answering 503 store_unavailable until it can"
                );
                tokio::select! {
                    _ = tokio::time::sleep(pause) => {}
                    _ = stop.changed() => return Ok(None),
                }
                pause = (pause * 2).min(MAX_PAUSE);
            }
            Err(err) => return Err(err),
        }
    }
}

/// Opens the gallery and loads its encoder (the slow part of starting).
async fn load(config: &ServeConfig) -> anyhow::Result<Service> {
    let store = match &config.database_url {
        Some(url) => {
            let options = crate::pgstore::PgOptions { read_only: config.read_only, ..Default::default() };
            store::ServedStore::Postgres(crate::pgstore::PgStore::open(url, None, &options).await?)
        }
        None => {
            let access = if config.read_only { Access::ReadOnly } else { Access::Write };
            let mut gallery = Gallery::open(&config.gallery_dir, access, None).await?;
            gallery.set_seal_threshold(config.seal_threshold);
            store::ServedStore::Embedded(gallery)
        }
    };
    let gallery_config = store.config();
    let encoder_config = EncoderConfig::from_id(&gallery_config.encoder)?;
    if let Some(trained) = &config.head {
        trained.ensure_in(&encoder_config)?;
    }
    let encoder = tokio::task::spawn_blocking(move || {
        Encoder::load(encoder_config, weights::var_builder(encoder_config.model, &Device::Cpu)?)
    })
    .await
    .context("loading the encoder")??;
    // Local features (re-ranking, and uploads' own) are kept in either store.
    let view = store.snapshot();
    let reranker = crate::rerank::Reranker::for_view(
        &view,
        &gallery_config.encoder,
        crate::rerank::RerankParams::with_k(config.rerank),
    )?;
    let local_features = view
        .local_layout()
        .map(|layout| crate::rerank::codec::LocalCodec::for_layout(layout, encoder.id()))
        .transpose()?;
    let calibration = crate::localize::calibration(&store, reranker.as_ref()).await?;
    // The window encoding is kept in either store, so uploads are encoded as the indexer encoded
    // the gallery, whichever store holds it.
    let shared_map = store.window_encoding().await?.as_deref() == Some("shared-map");
    Ok(Service {
        store,
        encoder: Arc::new(encoder),
        calibration,
        reranker,
        local_features,
        shared_map,
        ingest_wakeup: Notify::new(),
        job_finished: tokio::sync::broadcast::channel(64).0,
        disk_full: Default::default(),
    })
}
