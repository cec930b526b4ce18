//! Carrying the animation back: each user vertex near the fitted face gets the barycentric point
//! of its closest template triangle and a weight that falls smoothly from 1 to 0 with the
//! distance; a frame's template displacements are interpolated there and rotated and scaled
//! into the user's frame and units.

use super::similarity::Similarity;
use crate::mesh::Mesh;
use crate::mesh::bvh::TriangleBvh;
use crate::mesh::sampling::SamplingError;
use crate::mesh::vec3::{norm, sub};
use rayon::prelude::*;

/// Where one user vertex reads the template's displacements.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Link {
    /// Template triangle id.
    pub triangle: u32,
    pub barycentric: [f32; 3],
    /// 1 on the face, falling to 0 away from it.
    pub weight: f32,
    /// Distance to the fitted face, in model units.
    pub distance: f32,
}

/// The user mesh's vertices linked to the fitted template.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Correspondence {
    pub links: Vec<Link>,
    pub template_faces: Vec<[u32; 3]>,
    /// Model frame to user frame.
    pub to_user: Similarity,
}

/// Distances (model units) where the weight starts to fall and where it reaches 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Falloff {
    pub inner: f64,
    pub outer: f64,
}

impl Falloff {
    /// Smoothstep from 1 at `inner` to 0 at `outer`.
    pub fn weight(&self, distance: f64) -> f64 {
        if distance <= self.inner {
            return 1.0;
        }
        if distance >= self.outer {
            return 0.0;
        }
        let t = (distance - self.inner) / (self.outer - self.inner);
        1.0 - t * t * (3.0 - 2.0 * t)
    }
}

impl Correspondence {
    /// Link every vertex of `user` (user frame) to `fitted` (template topology, model frame).
    pub fn new(
        fitted: &Mesh,
        user: &Mesh,
        to_user: Similarity,
        falloff: Falloff,
    ) -> Result<Self, SamplingError> {
        let index = TriangleBvh::new(fitted)?;
        let links = user
            .vertices
            .par_iter()
            .map(|u| {
                let p = to_user.invert(u.map(f64::from));
                let (t, b) = index.nearest(p);
                let f = fitted.faces[t].map(|i| fitted.vertices[i as usize].map(f64::from));
                let q = std::array::from_fn(|k| b[0] * f[0][k] + b[1] * f[1][k] + b[2] * f[2][k]);
                let distance = norm(sub(p, q));
                Link {
                    triangle: t as u32,
                    barycentric: b.map(|x| x as f32),
                    weight: falloff.weight(distance) as f32,
                    distance: distance as f32,
                }
            })
            .collect();
        Ok(Self {
            links,
            template_faces: fitted.faces.clone(),
            to_user,
        })
    }

    /// User vertices with a non-zero weight.
    pub fn carried(&self) -> usize {
        self.links.iter().filter(|l| l.weight > 0.0).count()
    }

    /// One frame's template displacements (model frame and units) as displacements of the
    /// user's vertices (user frame and units).
    pub fn carry(&self, displacements: &[[f32; 3]]) -> Vec<[f32; 3]> {
        self.links
            .iter()
            .map(|l| {
                if l.weight <= 0.0 {
                    return [0.0; 3];
                }
                let f = self.template_faces[l.triangle as usize];
                let d: [f64; 3] = std::array::from_fn(|k| {
                    (0..3)
                        .map(|c| {
                            f64::from(l.barycentric[c]) * f64::from(displacements[f[c] as usize][k])
                        })
                        .sum::<f64>()
                        * f64::from(l.weight)
                });
                self.to_user.apply_vector(d).map(|x| x as f32)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn carries_interpolated_displacements_into_the_user_frame_with_falloff() {
        let fitted = crate::mesh::test_surface(3, |x, y| [x as f32, y as f32, 0.0]);
        let to_user = Similarity {
            scale: 10.0,
            translation: [5.0, 0.0, 0.0],
            ..Similarity::yaw(std::f64::consts::FRAC_PI_2)
        };
        let user_points = [[0.5, 0.5, 0.0], [1.0, 1.0, 0.5], [1.0, 1.0, 3.0]];
        let user = Mesh::new(
            user_points
                .iter()
                .map(|p| to_user.apply(*p).map(|x| x as f32))
                .collect(),
            vec![[0, 1, 2]],
        );
        let falloff = Falloff {
            inner: 0.1,
            outer: 1.0,
        };
        let c = Correspondence::new(&fitted, &user, to_user, falloff).unwrap();
        assert_eq!(c.carried(), 2);
        let d: Vec<[f32; 3]> = fitted.vertices.iter().map(|v| [v[0], 0.0, 0.0]).collect();
        let out = c.carry(&d);
        // x displacement 0.5 at (0.5, 0.5): rotated by 90 degrees about y to -z, scaled by 10.
        assert!((out[0][2] + 5.0).abs() < 1e-4, "{out:?}");
        assert!(out[0][0].abs() < 1e-4);
        let w = falloff.weight(0.5) as f32;
        assert!((out[1][2] + 10.0 * w).abs() < 1e-4, "{out:?}");
        assert_eq!(out[2], [0.0; 3]);
    }
}
