//! The tables a gallery carries. Vocabularies, whitenings and heads that are not compiled in are
//! resolved by hash from `$PANOLOC_HOME/tables`, which a gallery copied to another machine (or into
//! a container) leaves behind. So a gallery keeps a copy of the tables its encoder id names in its
//! own `tables/` folder, and opening it installs into the home any that the home lacks.

use std::path::Path;

use anyhow::Context;

use super::vlad::{self, TableHash, install_bytes, tables_dir};
use super::{Aggregator, EncoderConfig};

/// The file names (`vocab-1a2b3c4d.safetensors`) of the tables `config` names that are not
/// compiled in.
pub fn named_files(config: &EncoderConfig) -> Vec<String> {
    let mut names = Vec::new();
    if let Aggregator::Vlad { vocab, .. } = config.aggregator
        && !vlad::is_builtin_vocabulary(vocab)
    {
        names.push(file_name("vocab", vocab));
    }
    if let Aggregator::NetVlad { layer, .. } = config.aggregator {
        names.push(file_name(super::netvlad::KIND, layer));
    }
    if let Some(tuned) = config.tuned {
        names.push(file_name(super::tuned::KIND, tuned.hash));
    }
    if let Some(table) = config.whiten
        && !super::whiten::is_builtin(table.kind, table.hash)
    {
        names.push(file_name(table.kind.name(), table.hash));
    }
    names
}

/// Copies into `dir` each table of `config` that the home has and `dir` lacks; returns how many.
pub fn carry_into(dir: &Path, config: &EncoderConfig) -> anyhow::Result<usize> {
    let mut copied = 0;
    for name in named_files(config) {
        let (from, to) = (tables_dir().join(&name), dir.join(&name));
        if to.exists() || !from.exists() {
            continue;
        }
        let bytes = std::fs::read(&from).with_context(|| format!("reading {}", from.display()))?;
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        crate::durable::write_atomic(&to, |file| Ok(std::io::Write::write_all(file, &bytes)?))?;
        copied += 1;
    }
    Ok(copied)
}

/// Installs into the home each table file of `dir` that the home lacks, once its bytes are
/// checked against the hash its name gives; returns how many. A file that fails the check is
/// skipped with a warning: resolving its table later says what is missing.
pub fn install_carried(dir: &Path) -> anyhow::Result<usize> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Ok(0) };
    let mut installed = 0;
    for entry in entries {
        let path = entry?.path();
        let Some((kind, hash)) = parse_file_name(&path) else { continue };
        if tables_dir().join(file_name(kind, hash)).exists() {
            continue;
        }
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        if TableHash::of(&bytes) != hash {
            tracing::warn!(file = %path.display(), "a carried table does not hash to its name; not installed");
            continue;
        }
        install_bytes(kind, hash, &bytes)?;
        installed += 1;
    }
    Ok(installed)
}

fn file_name(kind: &str, hash: TableHash) -> String {
    format!("{kind}-{hash}.safetensors")
}

/// `KIND-HASH.safetensors` for the kinds an encoder id names.
fn parse_file_name(path: &Path) -> Option<(&'static str, TableHash)> {
    let stem = path.file_name()?.to_str()?.strip_suffix(".safetensors")?;
    let (kind, hash) = stem.split_once('-')?;
    let kind = ["vocab", "pca", "head", super::netvlad::KIND, super::tuned::KIND].into_iter().find(|k| *k == kind)?;
    Some((kind, TableHash::parse(hash).ok()?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_file_names_parse_back_and_others_are_ignored() {
        let hash = TableHash(0x1a2b_3c4d);
        for kind in ["vocab", "pca", "head", "netvlad", "blocks"] {
            let name = file_name(kind, hash);
            assert_eq!(parse_file_name(Path::new(&name)), Some((kind, hash)), "{name}");
        }
        for other in ["notes.txt", "pca-zz.safetensors", "lut-1a2b3c4d.safetensors", "pca-1a2b3c4d.safetensors.part"] {
            assert_eq!(parse_file_name(Path::new(other)), None, "{other}");
        }
    }

    #[test]
    fn a_shipped_vocabulary_is_not_carried_but_a_whitening_is() {
        let mut config = EncoderConfig::product_default();
        assert!(named_files(&config).is_empty(), "the default's vocabulary is compiled in");
        config.whiten =
            Some(super::super::WhitenRef { kind: super::super::ProjectionKind::Pca, dims: 8, hash: TableHash(7) });
        config.aggregator = Aggregator::Vlad { k: 32, vocab: TableHash(0x0bad_cafe) };
        assert_eq!(named_files(&config), ["vocab-0badcafe.safetensors", "pca-00000007.safetensors"]);
        config.aggregator = Aggregator::NetVlad { k: 32, layer: TableHash(0x0bad_f00d) };
        assert_eq!(named_files(&config), ["netvlad-0badf00d.safetensors", "pca-00000007.safetensors"]);
        config.tuned =
            Some(super::super::tuned::TunedRef { blocks: 1, embedding: false, hash: TableHash(0x0000_0b10) });
        let named = named_files(&config);
        assert_eq!(named, ["netvlad-0badf00d.safetensors", "blocks-00000b10.safetensors", "pca-00000007.safetensors"]);
    }
}
