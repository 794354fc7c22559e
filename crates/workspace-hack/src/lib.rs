//! Build-time only, no code: depending on this crate gives shared dependencies the same features in
//! every build of the workspace (tests, binaries, the Python wheel), so that they are compiled once
//! (see `Cargo.toml`).
