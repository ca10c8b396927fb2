//! Every ablation switch of the query does what the paper's ablation means,
//! and the pipeline rejects misuse with errors.

use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::hashgrid::normalize_features;
use qqslam_core::encoding::{
    CodeInit, EncodingError, QueryConfig, QueryEncoder, QueryGrads, QueryScratch, SceneBound,
    TsdfMode,
};
use qqslam_core::rng::SplitMix64;
use qqslam_core::tsdf::{TsdfConfig, TsdfVolume};
use qqslam_core::Arena;

const N: usize = 19;

fn bound() -> SceneBound {
    SceneBound::new([-1.0; 3], [1.0; 3])
}

fn points() -> Vec<f32> {
    let mut rng = SplitMix64::new(5);
    (0..3 * N).map(|_| rng.uniform(-0.8, 0.8)).collect()
}

struct Run {
    out: Vec<f32>,
    uq: Vec<f32>,
    u: Vec<f32>,
    g: Vec<f32>,
    codes: Vec<f32>,
}

fn run(cfg: QueryConfig, vol: Option<&TsdfVolume>) -> Run {
    let mut mbuf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, N).bytes()];
    let mut ma = Arena::new(&mut mbuf);
    let mut sa = Arena::new(&mut sbuf);
    let enc = QueryEncoder::new(cfg, &mut ma).unwrap();
    let mut scratch = QueryScratch::new(&cfg, N, &mut sa).unwrap();
    let mut out = vec![0f32; cfg.input_dim() * N];
    enc.forward(&points(), N, vol, &mut scratch, &mut out)
        .unwrap();
    Run {
        out,
        uq: scratch.quantized_coords().to_vec(),
        u: scratch.coords().to_vec(),
        g: scratch.features().to_vec(),
        codes: enc.codebook().codes().to_vec(),
    }
}

fn fused_volume(buf: &mut Vec<u8>) -> TsdfVolume<'_> {
    let cfg = TsdfConfig {
        resolution: 32,
        ..TsdfConfig::default()
    };
    *buf = vec![0u8; TsdfVolume::plan(&cfg).bytes()];
    let mut arena = Arena::new(buf);
    let mut vol = TsdfVolume::new(cfg, bound(), &mut arena).unwrap();
    let k = Intrinsics::new(30.0, 30.0, 31.5, 31.5, 64, 64).unwrap();
    let depth = vec![1.0f32; 64 * 64];
    let pose = Pose {
        rotation: glam::Mat3::IDENTITY,
        translation: glam::Vec3::new(0.0, 0.0, -1.0),
    };
    vol.fuse(&DepthView::new(64, 64, &depth).unwrap(), &k, &pose)
        .unwrap();
    vol
}

#[test]
fn ablation_switches() {
    let mut tb = Vec::new();
    let vol = fused_volume(&mut tb);
    let base = QueryConfig::for_bound(bound(), 0.02);
    let full = run(base, Some(&vol));
    let t_row = base.tsdf_row() * N..(base.tsdf_row() + 1) * N;
    // Paper: snapped coordinates, codes in rows 0..32, tanh(t) at p~.
    assert_ne!(full.u, full.uq);
    for i in 0..N {
        let (t, _) = vol.sample([full.uq[i], full.uq[N + i], full.uq[2 * N + i]]);
        assert!((full.out[t_row.start + i] - t.tanh()).abs() < 1e-6);
    }
    let t_values = &full.out[t_row.clone()];
    assert!(
        t_values.iter().any(|&t| t.abs() < 0.7),
        "some points lie near the fused plane"
    );

    // w/o Gridcor: continuous coordinates.
    let mut c = base;
    c.quantize_coords = false;
    let r = run(c, Some(&vol));
    assert_eq!(r.u, r.uq);
    assert_eq!(r.u, full.u);

    // w/o Codebook: rows 0..32 are the unit-length hash features themselves.
    let mut c = base;
    c.use_codebook = false;
    let r = run(c, Some(&vol));
    assert_eq!(&r.out[..32 * N], &r.g[..]);
    let mut g = r.g.clone();
    let mut norms = vec![0f32; N];
    normalize_features(&mut g, 32, N, &mut norms).unwrap();
    assert!(norms.iter().all(|&x| (x - 1.0).abs() < 1e-5));
    // With the codebook the rows are codes (unit, from the codebook).
    for i in 0..N {
        let col: Vec<f32> = (0..32).map(|f| full.out[f * N + i]).collect();
        assert!(full.codes.chunks_exact(32).any(|c| c == &col[..]));
    }

    // w/o TSDF: zero row. w/o TSDF1: sampled at the continuous point. w/o tanh: raw t.
    let mut c = base;
    c.tsdf = TsdfMode::Off;
    let r = run(c, None);
    assert!(r.out[t_row.clone()].iter().all(|&t| t == 0.0));
    let mut c = base;
    c.tsdf = TsdfMode::Continuous;
    let r = run(c, Some(&vol));
    for i in 0..N {
        let (t, _) = vol.sample([r.u[i], r.u[N + i], r.u[2 * N + i]]);
        assert!((r.out[t_row.start + i] - t.tanh()).abs() < 1e-6);
    }
    let mut c = base;
    c.tsdf_tanh = false;
    let r = run(c, Some(&vol));
    for i in 0..N {
        assert!((full.out[t_row.start + i] - r.out[t_row.start + i].tanh()).abs() < 1e-6);
    }

    // w/o Bernoulli: uniform codes (not all entries equal up to zeros); 64 / 256 codes.
    let mut c = base;
    c.codebook.init = CodeInit::Uniform;
    let r = run(c, Some(&vol));
    assert!(r.codes.iter().any(|&x| x < 0.0));
    assert!(full.codes.iter().all(|&x| x >= 0.0));
    for codes in [64, 256] {
        let mut c = base;
        c.codebook.codes = codes;
        assert_eq!(run(c, Some(&vol)).codes.len(), codes as usize * 32);
    }
    // Determinism: same config, same output.
    assert_eq!(run(base, Some(&vol)).out, full.out);
}

#[test]
fn misuse_is_an_error() {
    let cfg = QueryConfig::for_bound(bound(), 0.02);
    let mut mbuf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, N).bytes()];
    let mut ma = Arena::new(&mut mbuf);
    let mut sa = Arena::new(&mut sbuf);
    let enc = QueryEncoder::new(cfg, &mut ma).unwrap();
    let mut scratch = QueryScratch::new(&cfg, N, &mut sa).unwrap();
    let mut out = vec![0f32; cfg.input_dim() * (N + 1)];
    let p = vec![0f32; 3 * (N + 1)];
    assert_eq!(
        enc.forward(&p, N + 1, None, &mut scratch, &mut out),
        Err(EncodingError::BatchTooLarge { got: N + 1, max: N })
    );
    assert_eq!(
        enc.backward(
            &out[..cfg.input_dim() * N],
            &mut scratch,
            QueryGrads::default()
        ),
        Err(EncodingError::NoForward)
    );
    // The default mode needs a TSDF volume over the same bound.
    assert_eq!(
        enc.forward(
            &p[..3 * N],
            N,
            None,
            &mut scratch,
            &mut out[..cfg.input_dim() * N]
        ),
        Err(EncodingError::TsdfMismatch)
    );
    assert!(matches!(
        enc.forward(&p[..3 * N], N, None, &mut scratch, &mut out),
        Err(EncodingError::Shape(_))
    ));
    // Too small an arena.
    let mut tiny = vec![0u8; 100];
    let mut ta = Arena::new(&mut tiny);
    assert!(matches!(
        QueryEncoder::new(cfg, &mut ta),
        Err(EncodingError::Arena(_))
    ));
    // NaN points do not panic.
    let mut c = cfg;
    c.tsdf = TsdfMode::Off;
    let mut mbuf2 = vec![0u8; QueryEncoder::plan(&c).bytes()];
    let mut ma2 = Arena::new(&mut mbuf2);
    let enc2 = QueryEncoder::new(c, &mut ma2).unwrap();
    let bad = vec![f32::NAN; 3 * N];
    let mut o = vec![0f32; c.input_dim() * N];
    enc2.forward(&bad, N, None, &mut scratch, &mut o).unwrap();
    let inf = vec![f32::INFINITY; 3 * N];
    enc2.forward(&inf, N, None, &mut scratch, &mut o).unwrap();
    let mut dp = vec![0f32; 3 * N];
    enc2.backward(
        &o,
        &mut scratch,
        QueryGrads {
            table: None,
            points: Some(&mut dp),
        },
    )
    .unwrap();
}

/// `L_g`'s gradient reaches the hash table through the normalisation: compare
/// with central differences of `w ||sg[e] - g(table)||^2` (codes held fixed).
#[test]
fn commitment_gradient_reaches_the_table() {
    let mut cfg = QueryConfig::for_bound(bound(), 0.05);
    cfg.tsdf = TsdfMode::Off;
    cfg.grid.log2_table_size = 12;
    let mut mbuf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, N).bytes()];
    let mut ma = Arena::new(&mut mbuf);
    let mut sa = Arena::new(&mut sbuf);
    let mut enc = QueryEncoder::new(cfg, &mut ma).unwrap();
    let mut scratch = QueryScratch::new(&cfg, N, &mut sa).unwrap();
    let mut rng = SplitMix64::new(77);
    for v in enc.grid_mut().table_mut() {
        *v = rng.uniform(-0.5, 0.5);
    }
    let p = points();
    let mut out = vec![0f32; cfg.input_dim() * N];
    let w = 0.06f32;
    enc.forward(&p, N, None, &mut scratch, &mut out).unwrap();
    let ids = scratch.code_ids().to_vec();
    enc.commitment_loss(&mut scratch, w, None).unwrap();
    let zeros = vec![0f32; cfg.input_dim() * N];
    let mut tg = vec![0f32; enc.grid().table().len()];
    enc.backward(
        &zeros,
        &mut scratch,
        QueryGrads {
            table: Some(&mut tg),
            points: None,
        },
    )
    .unwrap();
    let codes = enc.codebook().codes().to_vec();
    let mut value = |enc: &QueryEncoder, scratch: &mut QueryScratch| -> f64 {
        enc.forward(&p, N, None, scratch, &mut out).unwrap();
        let g = scratch.features();
        let mut s = 0.0f64;
        for i in 0..N {
            for f in 0..32 {
                let e = f64::from(codes[ids[i] as usize * 32 + f]);
                s += (e - f64::from(g[f * N + i])).powi(2);
            }
        }
        f64::from(w) * s / N as f64
    };
    let touched: Vec<usize> = (0..tg.len()).filter(|&k| tg[k] != 0.0).collect();
    assert!(touched.len() > 50);
    for &k in touched.iter().step_by(11) {
        let old = enc.grid().table()[k];
        let mut diff = |h: f32| {
            enc.grid_mut().table_mut()[k] = old + h;
            let lp = value(&enc, &mut scratch);
            enc.grid_mut().table_mut()[k] = old - h;
            let lm = value(&enc, &mut scratch);
            enc.grid_mut().table_mut()[k] = old;
            (lp - lm) / (f64::from(old + h) - f64::from(old - h))
        };
        // Richardson: (4 D(h) - D(2h)) / 3.
        let fd = (4.0 * diff(0.02) - diff(0.04)) / 3.0;
        let err = (fd - f64::from(tg[k])).abs() / fd.abs().max(1e-4);
        assert!(err < 1e-3, "table[{k}]: fd {fd} vs {}", tg[k]);
    }
}
