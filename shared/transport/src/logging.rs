//! Log setup shared by the binaries: `RUST_LOG` wins over the default filter; colours
//! only on a terminal (the rehearsal writes each process's log to a file). Logs go to
//! stderr: stdout is for what a command prints for scripts (`ground ops`' JSON).

/// Installs the global tracing subscriber.
pub fn init(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| default_filter.into());
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
}
