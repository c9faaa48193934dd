//! Adam, global-norm gradient clipping and gradient accumulation.

use crate::Mat;

pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    m: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    t: u32,
}

impl Adam {
    pub fn new(lr: f32, params: &[Mat]) -> Adam {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            m: params.iter().map(|p| vec![0.0; p.d.len()]).collect(),
            v: params.iter().map(|p| vec![0.0; p.d.len()]).collect(),
            t: 0,
        }
    }
    pub fn step(&mut self, params: &mut [Mat], grads: &[Mat]) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let (b1, b2, lr, eps) = (self.beta1, self.beta2, self.lr, self.eps);
        for (k, (p, g)) in params.iter_mut().zip(grads).enumerate() {
            let (m, v) = (&mut self.m[k], &mut self.v[k]);
            // Compiled for the widest vector unit: +, ×, ÷ and √ are exact per element, so
            // the width never changes a bit.
            crate::fastmath::dispatch(crate::Elementwise(|| {
                for (((pi, &gi), mi), vi) in
                    p.d.iter_mut().zip(&g.d).zip(m.iter_mut()).zip(v.iter_mut())
                {
                    *mi = b1 * *mi + (1.0 - b1) * gi;
                    *vi = b2 * *vi + (1.0 - b2) * gi * gi;
                    let mh = *mi / bc1;
                    let vh = *vi / bc2;
                    *pi -= lr * mh / (vh.sqrt() + eps);
                }
            }))
        }
    }
}

/// Global L2 norm of a gradient set (summed in f64, in order).
pub fn global_norm(grads: &[Mat]) -> f32 {
    grads
        .iter()
        .flat_map(|g| g.d.iter())
        .map(|&x| (x as f64) * (x as f64))
        .sum::<f64>()
        .sqrt() as f32
}

/// Scales all gradients so that their global norm is at most `max`; returns the norm before.
pub fn clip_global_norm(grads: &mut [Mat], max: f32) -> f32 {
    let n = global_norm(grads);
    if n > max && n > 0.0 {
        let s = max / n;
        for g in grads.iter_mut() {
            for x in g.d.iter_mut() {
                *x *= s;
            }
        }
    }
    n
}

/// Sums gradients over mini-batches; `mean()` divides by their count.
pub struct Accumulator {
    pub sum: Vec<Mat>,
    pub count: usize,
}

impl Accumulator {
    pub fn new(params: &[Mat]) -> Accumulator {
        Accumulator {
            sum: params.iter().map(|p| Mat::zeros(p.r, p.c)).collect(),
            count: 0,
        }
    }
    pub fn add(&mut self, grads: &[Mat]) {
        for (s, g) in self.sum.iter_mut().zip(grads) {
            for (a, b) in s.d.iter_mut().zip(&g.d) {
                *a += b;
            }
        }
        self.count += 1;
    }
    pub fn mean(mut self) -> Vec<Mat> {
        let k = 1.0 / self.count.max(1) as f32;
        for s in self.sum.iter_mut() {
            for x in s.d.iter_mut() {
                *x *= k;
            }
        }
        self.sum
    }
}

/// An exponential moving average of a parameter set's iterates (Polyak averaging): after each
/// optimiser step, avg ← d·avg + (1 − d)·params, with d = min(`decay`, (1 + n)/(10 + n)) at
/// update n (from 0), so the first iterates are not held back by the starting weights. The
/// average of the iterates lies where a noisy constant-rate descent jitters about, not at one
/// draw of the jitter.
pub struct WeightAverage {
    decay: f32,
    updates: u32,
    avg: Vec<Mat>,
}

impl WeightAverage {
    pub fn new(decay: f32, params: &[Mat]) -> WeightAverage {
        WeightAverage {
            decay,
            updates: 0,
            avg: params.to_vec(),
        }
    }

    /// The decay update `n` (from 0) uses.
    pub fn decay_at(&self, n: u32) -> f32 {
        self.decay.min((1.0 + n as f32) / (10.0 + n as f32))
    }

    pub fn update(&mut self, params: &[Mat]) {
        let d = self.decay_at(self.updates);
        for (a, p) in self.avg.iter_mut().zip(params) {
            for (x, &y) in a.d.iter_mut().zip(&p.d) {
                *x = d * *x + (1.0 - d) * y;
            }
        }
        self.updates += 1;
    }

    pub fn into_mats(self) -> Vec<Mat> {
        self.avg
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_weight_average_follows_its_recurrence_from_the_starting_weights() {
        let start = vec![Mat::from_vec(1, 2, vec![1.0, -2.0])];
        let mut avg = WeightAverage::new(0.5, &start);
        let iterates = [[3.0f32, 0.0], [-1.0, 4.0], [2.0, 2.0]];
        let mut want = [1.0f32, -2.0];
        for (n, it) in iterates.iter().enumerate() {
            avg.update(&[Mat::from_vec(1, 2, it.to_vec())]);
            // (1 + n)/(10 + n) is below 0.5 for the first ones, then the decay itself.
            let d = ((1.0 + n as f32) / (10.0 + n as f32)).min(0.5);
            for (w, &x) in want.iter_mut().zip(it) {
                *w = d * *w + (1.0 - d) * x;
            }
        }
        assert_eq!(avg.decay_at(0), 0.1);
        assert_eq!(avg.decay_at(100), 0.5);
        assert_eq!(avg.into_mats()[0].d, want.to_vec());
    }

    #[test]
    fn a_weight_average_with_decay_zero_is_the_last_iterate() {
        let mut avg = WeightAverage::new(0.0, &[Mat::from_vec(1, 1, vec![5.0])]);
        avg.update(&[Mat::from_vec(1, 1, vec![0.25])]);
        avg.update(&[Mat::from_vec(1, 1, vec![-7.5])]);
        assert_eq!(avg.into_mats()[0].d, vec![-7.5]);
    }
}
