//! `panoloc demo`: the first thing a new user runs.
//!
//! It fetches the models and the geovisio demo images, then encodes the perspective photos and
//! prints how alike they are. (The service issue extends it to build a gallery and serve it.)

use candle_core::Device;
use clap::Args;
use panoloc::encoder::{Encoder, EncoderConfig, preprocess};
use panoloc::weights::{self, ModelKind};

#[derive(Args)]
pub struct DemoArgs {}

/// The geovisio perspective photos: e1..e5 were taken along one street.
const SAMPLE_PHOTOS: [&str; 5] = ["e1.jpg", "e2.jpg", "e3.jpg", "e4.jpg", "e5.jpg"];

pub fn run(_args: DemoArgs) -> anyhow::Result<()> {
    for kind in ModelKind::ALL {
        let path = weights::ensure(kind)?;
        println!("model {kind}: {}", path.display());
    }
    let data = panoloc::demo_data::ensure_geovisio()?;
    println!("demo images: {}", data.display());

    let config = EncoderConfig::default_for(ModelKind::MobileNetV2);
    let encoder = Encoder::load(config, &Device::Cpu)?;
    let images = SAMPLE_PHOTOS
        .iter()
        .map(|name| preprocess::open_image(&data.join(name), preprocess::DEFAULT_MAX_PIXELS))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let start = std::time::Instant::now();
    let descriptors = encoder.encode_images(&images)?;
    let elapsed = start.elapsed();
    println!(
        "encoded {} photos with {} ({} dims) in {:.0} ms",
        descriptors.len(),
        encoder.id(),
        encoder.dim(),
        elapsed.as_secs_f64() * 1e3
    );
    println!("cosine similarity:");
    print!("{:>8}", "");
    for name in SAMPLE_PHOTOS {
        print!("{name:>8}");
    }
    println!();
    for (name, a) in SAMPLE_PHOTOS.iter().zip(&descriptors) {
        print!("{name:>8}");
        for b in &descriptors {
            print!("{:>8.3}", a.similarity(b)?);
        }
        println!();
    }
    Ok(())
}
