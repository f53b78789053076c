#![allow(dead_code)]
//! What the studio tests share: a small fitted asset (full mode: skeleton, motion and
//! field) and a studio served on a free loopback port.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use skelgs_fit::config::{FitConfig, Preset};
use skelgs_fit::pipeline::{Mode, Pipeline, Quiet};
use skelgs_studio::{Options, Studio};
use skelgs_synth::dataset::{synthesize, SynthOptions};
use skelgs_synth::subjects::Subject;

pub const FRAMES: usize = 6;

/// A worm fitted in full mode at 64², made once per test binary: (dataset, asset).
pub fn fitted() -> (&'static Path, &'static Path) {
    static FITTED: OnceLock<(tempfile::TempDir, PathBuf, PathBuf)> = OnceLock::new();
    let f = FITTED.get_or_init(|| {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("worm");
        let options = SynthOptions {
            frames: FRAMES,
            size: 64,
            ..SynthOptions::default()
        };
        let ds = synthesize(&Subject::build("worm", 0).unwrap(), &options, &data, &|| {}).unwrap();
        // The editing tests want the extracted skeleton's many joints: a 40-step fit
        // barely bends, and simplification would merge most of them.
        let config = FitConfig::from_toml(
            Preset::Quick,
            "[static]\nsteps = 80\nnum_points = 1500\n[rigid]\nsteps = 40\n[rigid.simplify]\nenabled = false\n[nonrigid]\nsteps = 30\n",
            "the studio tests' config",
        )
        .unwrap();
        let asset = tmp.path().join("asset");
        Pipeline::new(&data, &ds, &asset, &config, Mode::Full, None, false)
            .unwrap()
            .run(&[], &mut Quiet)
            .unwrap();
        (tmp, data, asset)
    });
    (&f.1, &f.2)
}

/// A copy of the fitted asset in a new folder (for tests that write beside it).
pub fn asset_copy(into: &Path) -> PathBuf {
    let (_, asset) = fitted();
    let to = into.join("asset");
    std::fs::create_dir_all(&to).unwrap();
    for e in std::fs::read_dir(asset).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
    to
}

pub struct Served {
    pub addr: SocketAddr,
    pub studio: Arc<Studio>,
    pub runtime: tokio::runtime::Runtime,
}

impl Served {
    pub fn url(&self) -> String {
        self.studio.url(self.addr)
    }

    pub fn ws_url(&self) -> String {
        match &self.studio.token {
            Some(t) => format!("ws://{}/ws?token={t}", self.addr),
            None => format!("ws://{}/ws", self.addr),
        }
    }
}

/// Serves a studio of `options` (port 0) on its own runtime.
pub fn serve(options: Options) -> Served {
    let studio = Arc::new(skelgs_studio::open(&options).unwrap());
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let listener = runtime
        .block_on(skelgs_studio::server::bind(&options))
        .unwrap();
    let addr = listener.local_addr().unwrap();
    runtime.spawn(skelgs_studio::serve(listener, studio.clone()));
    Served {
        addr,
        studio,
        runtime,
    }
}

pub fn options(asset: &Path, out: &Path) -> Options {
    Options {
        asset: asset.to_path_buf(),
        dataset: Some(fitted().0.to_path_buf()),
        host: std::net::Ipv4Addr::LOCALHOST.into(),
        port: 0,
        out: Some(out.to_path_buf()),
    }
}
