//! Bodies: each object's parry shape at its pose, signed distances (meshes solid by winding
//! number) and the table as a box.

use anyhow::{Context, Result};
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::{Ball, Cuboid, Cylinder, SharedShape};

use super::{mesh_contains, parse_obj, Role, Scene, Shape};

/// An object's collision shape and pose.
#[derive(Clone)]
pub struct Body {
    pub name: String,
    pub role: Role,
    pub shape: SharedShape,
    pub pose: Isometry3<f64>,
    /// The shape's pose for parry (cylinders are y-up in parry, z-up here).
    pub shape_pose: Isometry3<f64>,
}

impl Body {
    /// Signed distance: negative inside. Meshes take their sign from the winding number
    /// ([`winding_number`]), not from parry: parry's `project_point(.., solid = true)` on a
    /// `TriMesh` never reports a point as inside, so a closed mesh would read as hollow.
    pub fn distance_to_point(&self, p: &Point3<f64>) -> f64 {
        if let Some(mesh) = self.shape.as_trimesh() {
            let local = self.shape_pose.inverse_transform_point(p);
            let d = (mesh.project_local_point(&local, false).point - local).norm();
            return if mesh_contains(mesh, &local) { -d } else { d };
        }
        let proj = self.shape.project_point(&self.shape_pose, p, true);
        if proj.is_inside {
            let proj_b = self.shape.project_point(&self.shape_pose, p, false);
            -(proj_b.point - p).norm()
        } else {
            (proj.point - p).norm()
        }
    }
    pub fn contains(&self, p: &Point3<f64>) -> bool {
        match self.shape.as_trimesh() {
            Some(mesh) => mesh_contains(mesh, &self.shape_pose.inverse_transform_point(p)),
            None => self.shape.contains_point(&self.shape_pose, p),
        }
    }
    /// Some point on the body's surface.
    pub fn surface_point(&self) -> Point3<f64> {
        match self.shape.as_trimesh() {
            Some(mesh) => self.shape_pose * mesh.vertices()[0],
            None => {
                // A point outside (beyond the bounding box's corner) projected onto the shape.
                let a = self.shape.compute_local_aabb();
                let outside = self.shape_pose * (a.maxs + (a.maxs - a.mins));
                self.shape
                    .project_point(&self.shape_pose, &outside, false)
                    .point
            }
        }
    }
    pub fn aabb(&self) -> (Point3<f64>, Point3<f64>) {
        let a = self.shape.compute_aabb(&self.shape_pose);
        (a.mins, a.maxs)
    }
}

impl Scene {
    pub fn bodies(&self, mesh: &dyn Fn(&str) -> Result<String>) -> Result<Vec<Body>> {
        self.objects
            .iter()
            .map(|o| {
                let pose = Scene::object_pose(o);
                let (shape, local) = match &o.shape {
                    Shape::Box { size } => (
                        SharedShape::new(Cuboid::new(
                            Vector3::new(size[0], size[1], size[2]) / 2.0,
                        )),
                        Isometry3::identity(),
                    ),
                    Shape::Sphere { radius } => {
                        (SharedShape::new(Ball::new(*radius)), Isometry3::identity())
                    }
                    Shape::Cylinder { radius, height } => (
                        SharedShape::new(Cylinder::new(height / 2.0, *radius)),
                        Isometry3::rotation(Vector3::x() * std::f64::consts::FRAC_PI_2),
                    ),
                    Shape::Mesh { path, scale } => {
                        let text = mesh(path)
                            .with_context(|| format!("object `{}`: mesh `{path}`", o.name))?;
                        (
                            SharedShape::new(parse_obj(&text, *scale, path)?),
                            Isometry3::identity(),
                        )
                    }
                };
                Ok(Body {
                    name: o.name.clone(),
                    role: o.role,
                    shape,
                    shape_pose: pose * local,
                    pose,
                })
            })
            .collect()
    }

    /// The table as a box whose top face is z = 0.
    pub fn table_body(&self) -> Body {
        let t = &self.table;
        let pose = Isometry3::translation(t.center[0], t.center[1], -t.thickness / 2.0);
        Body {
            name: "table".into(),
            role: Role::Obstacle,
            shape: SharedShape::new(Cuboid::new(Vector3::new(
                t.size[0] / 2.0,
                t.size[1] / 2.0,
                t.thickness / 2.0,
            ))),
            pose,
            shape_pose: pose,
        }
    }
}
