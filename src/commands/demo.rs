//! `panoloc demo`: the first command a new user runs. It fetches the models and the geovisio demo
//! panoramas, builds a gallery from them, renders a few sample query photos, and serves the web
//! page, printing its URL.

use std::path::PathBuf;

use clap::{Args, Parser};
use panoloc::encoder::preprocess;
use panoloc::weights::{self, ModelKind};
use panoloc::windows::gnomonic::View;

/// The geovisio 360° panoramas (EXIF GPS and GPano heading).
const PANORAMAS: [&str; 5] = ["1.jpg", "2.jpg", "3.jpg", "4.jpg", "5.jpg"];
/// Where each sample photo looks, degrees of yaw in its panorama.
const SAMPLE_YAWS: [f64; 2] = [70.0, 250.0];

#[derive(Args)]
pub struct DemoArgs {
    /// The gallery to build (or reuse); the one `serve` and `localize` then read by default.
    #[arg(long, default_value = panoloc::gallery::DEFAULT_DIR, env = "PANOLOC_GALLERY")]
    gallery: PathBuf,
    /// Where the sample query photos go.
    #[arg(long, default_value = "demo-queries")]
    queries: PathBuf,
    /// Address of the web page, as for `serve`.
    #[arg(long, default_value = "127.0.0.1:8080", env = "PANOLOC_ADDR")]
    addr: String,
    /// Build everything, then exit instead of serving.
    #[arg(long)]
    no_serve: bool,
}

/// Parses a subcommand's flags as its own command line would, so the demo gets exactly the
/// defaults a user gets.
#[derive(Parser)]
struct Flags<T: Args> {
    #[command(flatten)]
    inner: T,
}

fn flags<T: Args>(argv: &[String]) -> anyhow::Result<T> {
    Ok(Flags::<T>::try_parse_from(std::iter::once("panoloc".to_string()).chain(argv.iter().cloned()))?.inner)
}

pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    for kind in ModelKind::ALL {
        let path = weights::ensure(kind)?;
        println!("model {kind}: {}", path.display());
    }
    let data = panoloc::demo_data::ensure_geovisio()?;
    println!("demo panoramas: {}", data.display());

    let mut index_argv = vec!["--gallery".to_string(), args.gallery.display().to_string()];
    index_argv.extend(PANORAMAS.iter().map(|p| data.join(p).display().to_string()));
    super::index::run(flags(&index_argv)?)?;

    std::fs::create_dir_all(&args.queries)?;
    let mut written = Vec::new();
    for name in PANORAMAS {
        let panorama = preprocess::open_image(&data.join(name), preprocess::DEFAULT_MAX_PIXELS)?;
        for yaw in SAMPLE_YAWS {
            let photo = View::level(yaw, 60.0, 640, 480).render(&panorama);
            let path = args.queries.join(format!("pano{}_yaw{yaw:03}.jpg", name.trim_end_matches(".jpg")));
            photo.save(&path)?;
            written.push(path);
        }
    }
    println!("sample photos (pinhole views rendered from the panoramas) in {}:", args.queries.display());
    for path in &written {
        println!("  {}", path.display());
    }
    // e1..e5 are geovisio's perspective photos, but of other places (about 280 km from these
    // panoramas): they show what an answer without a match looks like.
    println!(
        "photos of other places (phone photos about 280 km away; the answer should be no confident match): \
         {}/e1.jpg .. e5.jpg",
        data.display()
    );
    let gallery = args.gallery.display();
    println!("gallery: {gallery} ({} panoramas)", PANORAMAS.len());
    let first = args.queries.join(format!("pano1_yaw{:03}.jpg", SAMPLE_YAWS[0]));
    // Shown, not claimed: a sample photo finds its panorama with a high confidence, and a photo of
    // another place finds nothing confidently.
    println!("localizing a sample photo and a photo of another place:");
    let mut localize_argv = vec!["--gallery".to_string(), gallery.to_string(), "--top-n".into(), "1".into()];
    localize_argv.extend([first.display().to_string(), data.join("e1.jpg").display().to_string()]);
    super::localize::run(flags(&localize_argv)?)?;
    println!("try next:");
    if args.no_serve {
        println!("  panoloc serve --gallery {gallery} --addr {}", args.addr);
    }
    println!("  open http://{}/ and drop a photo from {} on the page", args.addr, args.queries.display());
    println!("  curl -F image=@{} http://{}/v1/localize", first.display(), args.addr);
    println!("  panoloc localize --gallery {gallery} {}", first.display());
    if args.no_serve {
        return Ok(());
    }
    println!("serving (Ctrl-C stops the server)");
    super::serve::run(flags(&[
        "--gallery".to_string(),
        args.gallery.display().to_string(),
        "--addr".to_string(),
        args.addr,
    ])?)
}
