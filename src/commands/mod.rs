//! Subcommand implementations. Each parses its arguments and calls into the library.

pub mod bench;
pub mod bench_hostile;
pub mod bench_http;
pub mod bench_prior;
pub mod bench_search;
pub mod bench_stores;
pub mod calibrate;
pub mod demo;
pub mod embed;
pub mod env_bool;
pub mod eval;
pub mod gallery;
pub mod gallery_args;
pub mod health;
pub mod index;
pub mod localize;
pub mod make_queries;
pub mod migrate;
pub mod models;
pub mod serve;
pub mod train;
pub mod vocab;
