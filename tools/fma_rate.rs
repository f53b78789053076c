//! The core's own limits for the vector arithmetic of the compositing loops: the latency
//! of one fused multiply-add (a chain of dependent ones) and the rate of independent
//! ones (ten chains in flight), on 8-lane f32 vectors.
//!
//!     rustc -O tools/fma_rate.rs -o /tmp/fma_rate && /tmp/fma_rate
//!
//! Prints three rounds; read the quickest (a shared machine's first round is often slow).
//! From the latency and the four cycles an FMA takes on AMD's Zen 3 and Intel's recent
//! cores it also gives the clock.
//!
//! Then which other operations of those loops compete with the FMAs for their pipes:
//! eight FMA chains a step alone, and with four chains of one other operation beside
//! them. An operation that the FMA pipes also execute makes the step longer (a
//! multiplication does, by the two cycles its four take); one that runs on other pipes
//! leaves it as it was.

use std::arch::x86_64::*;
use std::time::Instant;

const CHAINS: usize = 10;

/// `CHAINS` independent chains of `steps` FMAs each.
#[target_feature(enable = "avx2,fma")]
unsafe fn independent(steps: usize) -> f32 {
    let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut acc = [_mm256_set1_ps(1.0); CHAINS];
    for _ in 0..steps {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, m, c);
        }
    }
    let sum = acc.iter().fold(_mm256_setzero_ps(), |s, &a| _mm256_add_ps(s, a));
    _mm256_cvtss_f32(sum)
}

/// One chain of `steps` dependent FMAs.
#[target_feature(enable = "avx2,fma")]
unsafe fn dependent(steps: usize) -> f32 {
    let (m, c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let mut a = _mm256_set1_ps(1.0);
    for _ in 0..steps {
        a = _mm256_fmadd_ps(a, m, c);
    }
    _mm256_cvtss_f32(a)
}

/// Eight FMA chains a step and, beside them, four chains of `other`.
macro_rules! beside_fmas {
    ($name:ident, |$b:ident, $m:ident, $c:ident| $other:expr) => {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $name(steps: usize) -> f32 {
            let ($m, $c) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
            let mut fmas = [_mm256_set1_ps(1.0); 8];
            let mut others = [_mm256_set1_ps(0.5); 4];
            for _ in 0..steps {
                for a in fmas.iter_mut() {
                    *a = _mm256_fmadd_ps(*a, $m, $c);
                }
                for $b in others.iter_mut() {
                    *$b = $other;
                }
            }
            let all = fmas.iter().chain(&others);
            _mm256_cvtss_f32(all.fold(_mm256_setzero_ps(), |s, &v| _mm256_add_ps(s, v)))
        }
    };
}
beside_fmas!(alone, |b, m, c| *b);
beside_fmas!(with_mul, |b, m, c| _mm256_mul_ps(*b, m));
beside_fmas!(with_add, |b, m, c| _mm256_add_ps(*b, c));
beside_fmas!(with_min, |b, m, c| _mm256_min_ps(*b, m));
beside_fmas!(with_max, |b, m, c| _mm256_max_ps(*b, c));
beside_fmas!(with_compare, |b, m, c| _mm256_cmp_ps::<_CMP_LE_OQ>(*b, m));
beside_fmas!(with_and, |b, m, c| _mm256_and_ps(*b, m));

fn main() {
    assert!(
        is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
        "this CPU lacks AVX2 or FMA"
    );
    let steps = 100_000_000;
    for _ in 0..3 {
        let t = Instant::now();
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        let keep = unsafe { independent(steps) };
        let rate = (CHAINS * steps) as f64 / t.elapsed().as_secs_f64();
        let t = Instant::now();
        // SAFETY: as above.
        let keep = keep + unsafe { dependent(steps) };
        let latency = t.elapsed().as_secs_f64() / steps as f64;
        println!(
            "independent: {:.2} G vector FMAs/s; dependent: {:.3} ns each \
             (a {:.2} GHz clock at four cycles) [{keep}]",
            rate / 1e9,
            latency * 1e9,
            4.0 / (latency * 1e9)
        );
    }
    let steps = steps / 5;
    let kinds: [(&str, unsafe fn(usize) -> f32); 7] = [
        ("8 FMAs alone", alone),
        ("+ 4 mul", with_mul),
        ("+ 4 add", with_add),
        ("+ 4 min", with_min),
        ("+ 4 max", with_max),
        ("+ 4 compare", with_compare),
        ("+ 4 and", with_and),
    ];
    for (name, kind) in kinds {
        let mut best = f64::INFINITY;
        let mut keep = 0.0;
        for _ in 0..3 {
            let t = Instant::now();
            // SAFETY: as above.
            keep += unsafe { kind(steps) };
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!("{name:>13}: {:.3} ns a step, the quickest of three [{keep}]", best / steps as f64 * 1e9);
    }
}
