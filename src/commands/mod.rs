//! Subcommand implementations. Each parses its arguments and calls into the library.

pub mod bench;
pub mod demo;
pub mod embed;
pub mod gallery;
pub mod gallery_args;
pub mod index;
pub mod localize;
pub mod models;
