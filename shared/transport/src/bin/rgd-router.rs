//! `rgd-router --config FILE`: a Zenoh router (the zenoh crate in router mode) for one
//! site of a deployment (docs/deployment.md): its listeners, TLS, the links to the other
//! sites' routers and its access control all come from the Zenoh configuration file.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use zenoh::Wait;

fn main() {
    transport::logging::init("warn");
    let mut args = std::env::args().skip(1);
    let config = match (args.next().as_deref(), args.next(), args.next()) {
        (Some("--config"), Some(p), None) => p,
        _ => {
            eprintln!(
                "usage: rgd-router --config FILE (a Zenoh configuration, JSON5, mode \"router\")"
            );
            std::process::exit(2);
        }
    };
    let cfg = match zenoh::Config::from_file(&config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("rgd-router: {config}: {e}");
            std::process::exit(1);
        }
    };
    if cfg.get_json("mode").ok().as_deref() != Some("\"router\"") {
        eprintln!("rgd-router: {config}: mode must be \"router\"");
        std::process::exit(1);
    }
    let session = match zenoh::open(cfg).wait() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("rgd-router: cannot start: {e}");
            std::process::exit(1);
        }
    };
    println!("rgd-router {} up ({config})", session.zid());
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    if let Err(e) = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed)) {
        eprintln!("rgd-router: {e}");
    }
    while !stop.load(Ordering::Relaxed) {
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = session.close().wait();
}
