//! Named parameter groups and Adam, with the exponential learning-rate schedule of 3DGS.

use serde::{Deserialize, Serialize};
use skelgs_core::tensors::{NamedTensor, TensorFile};

/// Adam's constants, as 3DGS uses them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for Adam {
    fn default() -> Self {
        Adam {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

/// Learning rate over steps: log-linear from `lr_init` to `lr_final` over `max_steps`,
/// optionally damped at the start: with `delay_steps > 0` the rate is multiplied by
/// `delay_mult + (1 − delay_mult) sin(π/2 · clamp(step / delay_steps))`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    pub lr_init: f32,
    pub lr_final: f32,
    pub max_steps: u32,
    pub delay_steps: u32,
    pub delay_mult: f32,
}

impl Schedule {
    /// A constant rate.
    pub fn constant(lr: f32) -> Schedule {
        Schedule {
            lr_init: lr,
            lr_final: lr,
            max_steps: 1,
            delay_steps: 0,
            delay_mult: 1.0,
        }
    }

    /// Exponential decay from `lr_init` to `lr_final` over `max_steps`.
    pub fn exponential(lr_init: f32, lr_final: f32, max_steps: u32) -> Schedule {
        Schedule {
            lr_init,
            lr_final,
            max_steps,
            delay_steps: 0,
            delay_mult: 1.0,
        }
    }

    /// The rate at `step` (0-based).
    pub fn lr(&self, step: u32) -> f32 {
        if self.lr_init == 0.0 && self.lr_final == 0.0 {
            return 0.0;
        }
        let delay = if self.delay_steps > 0 {
            let t = (step as f64 / self.delay_steps as f64).clamp(0.0, 1.0);
            self.delay_mult as f64
                + (1.0 - self.delay_mult as f64) * (0.5 * std::f64::consts::PI * t).sin()
        } else {
            1.0
        };
        let t = (step as f64 / self.max_steps.max(1) as f64).clamp(0.0, 1.0);
        let log_lerp =
            ((self.lr_init as f64).ln() * (1.0 - t) + (self.lr_final as f64).ln() * t).exp();
        (delay * log_lerp) as f32
    }
}

/// One optimised tensor: values, gradient, Adam moments, schedule and frozen flag. Rows
/// of `row` values can be appended, dropped or reset, which densification needs.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamGroup {
    pub name: String,
    /// Values per row (3 for positions, 4 for quaternions, …).
    pub row: usize,
    pub values: Vec<f32>,
    pub grad: Vec<f32>,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    pub schedule: Schedule,
    pub frozen: bool,
    /// Adam steps taken (for the bias correction).
    pub steps: u32,
}

impl ParamGroup {
    pub fn new(name: &str, row: usize, values: Vec<f32>, schedule: Schedule) -> ParamGroup {
        assert!(
            row > 0 && values.len().is_multiple_of(row),
            "{name}: values are not whole rows"
        );
        let n = values.len();
        ParamGroup {
            name: name.to_string(),
            row,
            values,
            grad: vec![0.0; n],
            m: vec![0.0; n],
            v: vec![0.0; n],
            schedule,
            frozen: false,
            steps: 0,
        }
    }

    pub fn rows(&self) -> usize {
        self.values.len() / self.row
    }

    pub fn zero_grad(&mut self) {
        self.grad.iter_mut().for_each(|g| *g = 0.0);
    }

    /// One Adam step at schedule step `step`, using and then keeping `grad`. A frozen
    /// group does not move.
    pub fn adam_step(&mut self, adam: &Adam, step: u32) {
        if self.frozen {
            return;
        }
        self.steps += 1;
        let lr = self.schedule.lr(step);
        let bias1 = 1.0 - (adam.beta1 as f64).powi(self.steps as i32);
        let bias2 = 1.0 - (adam.beta2 as f64).powi(self.steps as i32);
        let step_size = (lr as f64 / bias1) as f32;
        let bias2_sqrt = (bias2.sqrt()) as f32;
        let (b1, b2, eps) = (adam.beta1, adam.beta2, adam.eps);
        // Zipped slices, taken apart before the loop: indexing the fields through the
        // `self` that `simd!`'s closure captures reloads every vector's pointer after each
        // store and does not vectorise (a sixth of a non-rigid step's samples).
        let values = self.values.iter_mut().zip(&self.grad);
        let moments = self.m.iter_mut().zip(self.v.iter_mut());
        skelgs_core::simd!(for ((x, &g), (m, v)) in values.zip(moments) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            let denom = v.sqrt() / bias2_sqrt + eps;
            *x -= step_size * *m / denom;
        })
    }

    /// Keeps the rows where `keep` is true (values, gradient and moments).
    pub fn retain_rows(&mut self, keep: &[bool]) {
        assert_eq!(keep.len(), self.rows(), "{}: mask length", self.name);
        let row = self.row;
        for buf in [&mut self.values, &mut self.grad, &mut self.m, &mut self.v] {
            let mut w = 0;
            for (r, &k) in keep.iter().enumerate() {
                if k {
                    buf.copy_within(r * row..(r + 1) * row, w * row);
                    w += 1;
                }
            }
            buf.truncate(w * row);
        }
    }

    /// Appends rows with zero gradient and zero moments (a new parameter's fresh state).
    pub fn append_rows(&mut self, values: &[f32]) {
        assert!(
            values.len().is_multiple_of(self.row),
            "{}: partial row",
            self.name
        );
        self.values.extend_from_slice(values);
        let n = self.values.len();
        for buf in [&mut self.grad, &mut self.m, &mut self.v] {
            buf.resize(n, 0.0);
        }
    }

    /// Replaces every value and clears the moments (3DGS does this on an opacity reset).
    pub fn replace_values(&mut self, values: Vec<f32>) {
        assert_eq!(values.len(), self.values.len(), "{}: size", self.name);
        self.values = values;
        self.m.iter_mut().for_each(|x| *x = 0.0);
        self.v.iter_mut().for_each(|x| *x = 0.0);
    }

    /// Values and Adam moments as checkpoint tensors `NAME.values`, `NAME.m`, `NAME.v`.
    pub fn to_tensors(&self) -> [NamedTensor; 3] {
        let shape = [self.rows(), self.row];
        [
            NamedTensor::f32(&format!("{}.values", self.name), &shape, &self.values),
            NamedTensor::f32(&format!("{}.m", self.name), &shape, &self.m),
            NamedTensor::f32(&format!("{}.v", self.name), &shape, &self.v),
        ]
    }

    /// Restores `rows` rows of values and moments from a checkpoint, and the step count.
    pub fn restore(
        &mut self,
        file: &TensorFile,
        rows: usize,
        steps: u32,
    ) -> skelgs_core::Result<()> {
        let shape = [rows, self.row];
        self.values = file.f32(&format!("{}.values", self.name), &shape)?;
        self.m = file.f32(&format!("{}.m", self.name), &shape)?;
        self.v = file.f32(&format!("{}.v", self.name), &shape)?;
        self.grad = vec![0.0; self.values.len()];
        self.steps = steps;
        Ok(())
    }

    /// The first non-finite gradient entry, if any.
    ///
    /// Every step asks, of every parameter: a chunk is tested at once by the largest of
    /// its exponent fields (all ones only for ±∞ and NaN), an integer maximum that
    /// vectorises where a search that stops at the first hit does not, and only a chunk
    /// that holds one is searched.
    pub fn first_non_finite_grad(&self) -> Option<usize> {
        const EXPONENT: u32 = 0x7f80_0000;
        const CHUNK: usize = 1024;
        self.grad.chunks(CHUNK).enumerate().find_map(|(c, chunk)| {
            let widest = chunk.iter().fold(0, |m, g| m.max(g.to_bits() & EXPONENT));
            if widest != EXPONENT {
                return None;
            }
            chunk
                .iter()
                .position(|g| !g.is_finite())
                .map(|i| CHUNK * c + i)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_non_finite_gradient_is_found_in_any_chunk() {
        let mut p = ParamGroup::new("x", 1, vec![0.0; 5000], Schedule::constant(0.1));
        p.grad
            .iter_mut()
            .enumerate()
            .for_each(|(i, g)| *g = i as f32 * -1e30);
        assert_eq!(p.first_non_finite_grad(), None);
        p.grad[4999] = f32::MAX;
        assert_eq!(p.first_non_finite_grad(), None);
        for (at, bad) in [
            (4999, f32::NAN),
            (3000, f32::NEG_INFINITY),
            (1023, f32::INFINITY),
        ] {
            p.grad[at] = bad;
            assert_eq!(p.first_non_finite_grad(), Some(at), "{bad} at {at}");
        }
        p.grad[0] = -f32::NAN;
        assert_eq!(p.first_non_finite_grad(), Some(0));
    }

    #[test]
    fn adam_matches_hand_computed_steps() {
        // One parameter, gradient 0.5 then −1, lr 0.1, β 0.9 / 0.999, ε 1e-15.
        // Step 1: m = 0.05, v = 2.5e-4, m̂ = 0.5, v̂ = 0.25 → x −= 0.1 · 0.5 / 0.5 = 0.1.
        // Step 2: m = 0.045 − 0.1 = −0.055, v = 2.4975e-4 + 1e-3 = 1.24975e-3,
        //         m̂ = −0.055 / 0.19 = −0.289474, v̂ = 1.24975e-3 / 1.999e-3 = 0.625188,
        //         x −= 0.1 · (−0.289474) / 0.790688 = −0.0366103.
        let mut p = ParamGroup::new("x", 1, vec![1.0], Schedule::constant(0.1));
        let adam = Adam::default();
        p.grad[0] = 0.5;
        p.adam_step(&adam, 0);
        assert!((p.values[0] - 0.9).abs() < 1e-6, "{}", p.values[0]);
        p.grad[0] = -1.0;
        p.adam_step(&adam, 1);
        assert!(
            (p.values[0] - (0.9 + 0.036_610_3)).abs() < 1e-6,
            "{}",
            p.values[0]
        );
        let frozen_before = p.values.clone();
        p.frozen = true;
        p.adam_step(&adam, 2);
        assert_eq!(p.values, frozen_before);
    }

    #[test]
    fn exponential_schedule_with_delay() {
        let mut s = Schedule::exponential(1e-3, 1e-5, 100);
        assert!((s.lr(0) - 1e-3).abs() < 1e-9);
        assert!((s.lr(50) - 1e-4).abs() < 1e-9, "geometric midpoint");
        assert!((s.lr(100) - 1e-5).abs() < 1e-11);
        assert!((s.lr(500) - 1e-5).abs() < 1e-11, "held after max_steps");
        s.delay_steps = 10;
        s.delay_mult = 0.02;
        assert!((s.lr(0) - 0.02e-3).abs() < 1e-9);
        // Step 5: 0.02 + 0.98 sin(π/4) = 0.712965; base 1e-3 · 0.01^0.05 = 7.943282e-4.
        assert!((s.lr(5) - 0.712_965 * 7.943_282e-4).abs() < 1e-9);
        assert_eq!(Schedule::constant(0.0).lr(3), 0.0);
    }

    #[test]
    fn rows_are_kept_appended_and_reset() {
        let mut p = ParamGroup::new(
            "p",
            2,
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            Schedule::constant(0.1),
        );
        p.m = vec![0.1; 6];
        p.retain_rows(&[true, false, true]);
        assert_eq!(p.values, vec![1.0, 2.0, 5.0, 6.0]);
        assert_eq!(p.m.len(), 4);
        p.append_rows(&[7.0, 8.0]);
        assert_eq!(p.rows(), 3);
        assert_eq!(&p.m[4..], &[0.0, 0.0]);
        p.replace_values(vec![0.0; 6]);
        assert!(p.m.iter().all(|&x| x == 0.0));
    }
}
