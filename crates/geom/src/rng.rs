//! Geometry's random stream: the workspace's SplitMix64 ([`rng`]) with the draws sampling needs
//! (ranges, normals, directions). Its seed constant is part of the bits of every scene-derived
//! artifact (starts, RRT* trees, mask noise).

use nalgebra::Vector3;

pub struct Rng(rng::SplitMix64);
impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(rng::SplitMix64::from_state(seed ^ 0x9E37_79B9_7F4A_7C15))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0.uniform_f64()
    }
    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.uniform()
    }
    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }
    /// A uniformly distributed unit vector.
    pub fn unit_vector(&mut self) -> Vector3<f64> {
        loop {
            let v = Vector3::new(self.normal(), self.normal(), self.normal());
            if v.norm() > 1e-9 {
                return v.normalize();
            }
        }
    }
}
