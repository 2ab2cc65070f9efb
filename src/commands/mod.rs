//! Subcommand implementations. Each parses its arguments and calls into the library.

pub mod bench;
pub mod demo;
pub mod embed;
pub mod models;
