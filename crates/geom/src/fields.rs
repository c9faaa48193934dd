//! The paper's 2D potentials from instance masks (Sec. IV-A), and mask noise standing in for
//! detector error.
//!
//! d = signed EDT (negative inside). Goal: φ_g = −β_g/(d + ε) outside, −β_g/ε inside (an absent
//! goal mask gives 0). Obstacles: φ_o = α_r exp(−β_O d). φ = Σ. The image gradient is by central
//! differences (one-sided at the border), u along columns, v along rows.

use crate::edt::{signed_edt, squared_edt};

#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct PotentialConstants {
    /// α_r: the obstacles' repulsive peak, φ_o = α_r exp(−β_O d).
    pub alpha_r: f64,
    /// β_g: the goal's attraction, φ_g = −β_g/(d + ε).
    pub beta_g: f64,
    /// ε (px) of φ_g = −β_g/(d + ε): its depth inside the goal mask.
    pub epsilon: f64,
    /// Repulsive decay (1/px).
    pub beta_o: f64,
}
impl Default for PotentialConstants {
    fn default() -> Self {
        PotentialConstants {
            alpha_r: 100.0,
            beta_g: 2000.0,
            epsilon: 0.1,
            beta_o: 1.0 / 40.0,
        }
    }
}

/// φ over the image from one goal mask (maybe empty) and the obstacle masks.
pub fn potential(
    goal: &[bool],
    obstacles: &[&[bool]],
    w: usize,
    h: usize,
    k: &PotentialConstants,
) -> Vec<f64> {
    let mut phi = vec![0f64; w * h];
    if goal.iter().any(|&b| b) {
        let d = signed_edt(goal, w, h);
        for (p, &di) in phi.iter_mut().zip(&d) {
            *p += if di > 0.0 {
                -k.beta_g / (di as f64 + k.epsilon)
            } else {
                -k.beta_g / k.epsilon
            };
        }
    }
    for m in obstacles {
        if !m.iter().any(|&b| b) {
            continue;
        }
        let d = signed_edt(m, w, h);
        for (p, &di) in phi.iter_mut().zip(&d) {
            *p += k.alpha_r * (-k.beta_o * di as f64).exp();
        }
    }
    phi
}

/// (∂φ/∂u, ∂φ/∂v) by central differences, one-sided at the border.
pub fn gradient(phi: &[f64], w: usize, h: usize) -> (Vec<f64>, Vec<f64>) {
    let at = |x: usize, y: usize| phi[y * w + x];
    let mut gu = vec![0.0; w * h];
    let mut gv = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            gu[y * w + x] = if w < 2 {
                0.0
            } else if x == 0 {
                at(1, y) - at(0, y)
            } else if x == w - 1 {
                at(x, y) - at(x - 1, y)
            } else {
                (at(x + 1, y) - at(x - 1, y)) / 2.0
            };
            gv[y * w + x] = if h < 2 {
                0.0
            } else if y == 0 {
                at(x, 1) - at(x, 0)
            } else if y == h - 1 {
                at(x, y) - at(x, y - 1)
            } else {
                (at(x, y + 1) - at(x, y - 1)) / 2.0
            };
        }
    }
    (gu, gv)
}

/// Dilates (k > 0) or erodes (k < 0) a mask by exactly |k| px in Euclidean distance between
/// pixel centres: dilation adds every pixel within k of the mask; erosion keeps the mask pixels
/// farther than |k| from the nearest background pixel.
pub fn morph(mask: &[bool], w: usize, h: usize, k: i32) -> Vec<bool> {
    if k == 0 {
        return mask.to_vec();
    }
    let kk = (k as f32) * (k as f32);
    if k > 0 {
        let d2 = squared_edt(mask, w, h);
        d2.iter().map(|&d| d <= kk).collect()
    } else {
        let inv: Vec<bool> = mask.iter().map(|b| !b).collect();
        let d2 = squared_edt(&inv, w, h);
        d2.iter().map(|&d| d > kk).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morph_is_exactly_k_pixels() {
        let (w, h) = (41, 41);
        let mut m = vec![false; w * h];
        m[20 * w + 20] = true;
        let d = morph(&m, w, h, 5);
        // A disk of radius 5 around the single pixel.
        for y in 0..h {
            for x in 0..w {
                let r2 = (x as i32 - 20).pow(2) + (y as i32 - 20).pow(2);
                assert_eq!(d[y * w + x], r2 <= 25, "({x},{y})");
            }
        }
        // Eroding the disk by 5 leaves exactly the pixels more than 5 from outside it.
        let e = morph(&d, w, h, -2);
        let outside: Vec<(i32, i32)> = (0..h)
            .flat_map(|y| (0..w).map(move |x| (x as i32, y as i32)))
            .filter(|&(x, y)| !d[y as usize * w + x as usize])
            .collect();
        for y in 0..h {
            for x in 0..w {
                let nearest = outside
                    .iter()
                    .map(|&(a, b)| (a - x as i32).pow(2) + (b - y as i32).pow(2))
                    .min()
                    .unwrap();
                assert_eq!(e[y * w + x], nearest > 4, "({x},{y})");
            }
        }
    }

    #[test]
    fn goal_attracts_and_obstacles_repel() {
        let (w, h) = (30, 10);
        let mut goal = vec![false; w * h];
        let mut obs = vec![false; w * h];
        for y in 3..7 {
            goal[y * w + 5] = true;
            obs[y * w + 25] = true;
        }
        let phi = potential(&goal, &[&obs], w, h, &PotentialConstants::default());
        let (gu, _) = gradient(&phi, w, h);
        // Between them, φ rises from the goal toward the obstacle.
        for x in 7..23 {
            assert!(gu[5 * w + x] > 0.0, "x = {x}");
        }
        // Inside the goal: −β_g/ε plus the obstacle's term at distance 20 px.
        let want = -2000.0 / 0.1 + 100.0 * (-20.0f64 / 40.0).exp();
        assert!(
            (phi[5 * w + 5] - want).abs() < 1e-9,
            "{} vs {want}",
            phi[5 * w + 5]
        );
        // Inside the obstacle at depth 1 px: d = −1.
        let want_o = -2000.0 / (20.0 + 0.1) + 100.0 * (1.0f64 / 40.0).exp();
        assert!((phi[5 * w + 25] - want_o).abs() < 1e-9);
    }
}
