//! Scene files (`scenes/*.ron`): the table, the robot base, the objects with their roles and
//! shapes, the camera orbit, the grasp and start-pose specs. Units: metres, radians inside;
//! fields ending `_deg` are degrees. World frame: z up, table top at z = 0. `scenes/README.md`
//! documents every field.
//!
//! [`Scene::parse`] validates what the file alone decides: names, finite positive sizes, objects
//! resting on (not off or under) the table, no two objects overlapping, every camera outside every
//! object and seeing the goal. Whether the arm can reach the grasp needs the arm:
//! [`crate::grasp::parse_reachable`] adds that check (the `scene` stage uses it), so this module
//! depends on no robot code.

use anyhow::{anyhow, Result};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::camera::Camera;

// One topic a file: the schema and scene-level queries here; bodies (shapes, signed distance)
// in body.rs; meshes (.obj, winding number) in mesh.rs; validation in validate.rs.
mod body;
mod mesh;
mod validate;

pub use body::Body;
pub use mesh::{box_obj, mesh_contains, parse_obj, winding_number};

/// Fixed-size arrays are tuples to serde (RON would want `(1, 2)`): scene files write lists
/// `[1, 2]`, read as a Vec and checked for length.
fn arr<'de, D: serde::Deserializer<'de>, const N: usize>(d: D) -> Result<[f64; N], D::Error> {
    let v: Vec<f64> = Deserialize::deserialize(d)?;
    v.try_into().map_err(|v: Vec<f64>| {
        serde::de::Error::custom(format!("expected a list of {N} numbers, got {}", v.len()))
    })
}
fn opt_arr<'de, D: serde::Deserializer<'de>, const N: usize>(
    d: D,
) -> Result<Option<[f64; N]>, D::Error> {
    let v: Option<Vec<f64>> = Deserialize::deserialize(d)?;
    v.map(|v| {
        v.try_into().map_err(|v: Vec<f64>| {
            serde::de::Error::custom(format!("expected a list of {N} numbers, got {}", v.len()))
        })
    })
    .transpose()
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Role {
    Goal,
    Obstacle,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub enum Shape {
    /// Full extents along the object's x, y, z (m).
    Box {
        #[serde(deserialize_with = "arr")]
        size: [f64; 3],
    },
    /// Axis along z; radius and full height (m).
    Cylinder {
        radius: f64,
        height: f64,
    },
    Sphere {
        radius: f64,
    },
    /// A Wavefront .obj (vertices `v`, faces `f`) from the scene's meshes folder, scaled, centred
    /// as written (its origin is the object's position).
    Mesh {
        path: String,
        scale: f64,
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Object {
    pub name: String,
    pub role: Role,
    pub shape: Shape,
    /// Centre of the shape (m, world).
    #[serde(deserialize_with = "arr")]
    pub position: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
    /// Linear RGB in [0, 1].
    #[serde(deserialize_with = "arr")]
    pub colour: [f64; 3],
    /// The object it rests on (its lowest point on that object's top); default: the table.
    #[serde(default)]
    pub on: Option<String>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Table {
    /// Extent along x and y (m); the top is at z = 0.
    #[serde(deserialize_with = "arr")]
    pub size: [f64; 2],
    /// Centre of the top (m).
    #[serde(deserialize_with = "arr")]
    pub center: [f64; 2],
    #[serde(default = "default_table_thickness")]
    pub thickness: f64,
    #[serde(deserialize_with = "arr")]
    pub colour: [f64; 3],
}
fn default_table_thickness() -> f64 {
    0.05
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Robot {
    /// Position of the UR10 base (DH frame 0) in the world (m).
    #[serde(deserialize_with = "arr")]
    pub position: [f64; 3],
    #[serde(default)]
    pub yaw_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Gripper {
    /// Finger opening (m): the finger points sit at ±width/2 across the grasp.
    pub width: f64,
    /// Radius the planner must keep from obstacles (m); starts keep it too.
    pub radius: f64,
    /// Flange to TCP along the tool z axis (m).
    pub tcp_offset: f64,
}
impl Default for Gripper {
    fn default() -> Self {
        Gripper {
            width: 0.09,
            radius: 0.07,
            tcp_offset: 0.15,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraOrbit {
    pub count: usize,
    /// Distance from the orbit centre (m).
    pub radius: f64,
    /// Elevation rings above the table plane (degrees); views are spread over them.
    pub elevations_deg: Vec<f64>,
    pub width: usize,
    pub height: usize,
    /// Vertical field of view (degrees).
    pub fov_deg: f64,
    /// Orbit centre (m); default: the goal's centre.
    #[serde(default, deserialize_with = "opt_arr")]
    pub center: Option<[f64; 3]>,
    /// Ray sampling bounds for training (m).
    pub near: f64,
    pub far: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum GraspSpec {
    /// Top-down across the goal's narrowest horizontal extent, the TCP `depth` below its top.
    Auto { depth: f64 },
    /// TCP position (m) and orientation quaternion [w, x, y, z] (tool z = approach direction).
    Explicit {
        #[serde(deserialize_with = "arr")]
        position: [f64; 3],
        #[serde(deserialize_with = "arr")]
        quat_wxyz: [f64; 4],
    },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartSpec {
    /// Starts whose straight segment to the grasp passes within the gripper radius of an obstacle.
    pub blocked: usize,
    pub unblocked: usize,
    pub seed: u64,
    /// Box the start positions are drawn from (m, world).
    #[serde(deserialize_with = "arr")]
    pub region_min: [f64; 3],
    #[serde(deserialize_with = "arr")]
    pub region_max: [f64; 3],
    /// Largest tilt of the start orientation from the grasp orientation (degrees).
    pub max_tilt_deg: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    pub name: String,
    pub table: Table,
    pub robot: Robot,
    #[serde(default)]
    pub gripper: Gripper,
    pub objects: Vec<Object>,
    pub cameras: CameraOrbit,
    pub grasp: GraspSpec,
    pub starts: StartSpec,
}

impl Scene {
    /// Parses and validates a scene (not its reach: see [`crate::grasp::parse_reachable`]).
    /// `mesh` reads a mesh file named in the scene.
    pub fn parse(text: &str, what: &str, mesh: &dyn Fn(&str) -> Result<String>) -> Result<Scene> {
        let scene: Scene = ron::Options::default()
            .with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME)
            .from_str(text)
            .map_err(|e| {
                anyhow!(
                    "{what}:{}:{}: {}",
                    e.span.start.line,
                    e.span.start.col,
                    e.code
                )
            })?;
        scene.validate(what, mesh)?;
        Ok(scene)
    }

    pub fn goal(&self) -> &Object {
        self.objects
            .iter()
            .find(|o| o.role == Role::Goal)
            .expect("validated: one goal")
    }

    pub fn object_pose(o: &Object) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(o.position[0], o.position[1], o.position[2]),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), o.yaw_deg.to_radians()),
        )
    }

    /// The robot's DH frame 0 in the world.
    pub fn robot_base(&self) -> Isometry3<f64> {
        let p = self.robot.position;
        Isometry3::from_parts(
            Translation3::new(p[0], p[1], p[2]),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.robot.yaw_deg.to_radians()),
        )
    }
    /// Orbit centre: the given one, or the goal's centre.
    pub fn orbit_center(&self) -> Point3<f64> {
        let c = self.cameras.center.unwrap_or(self.goal().position);
        Point3::new(c[0], c[1], c[2])
    }

    /// The cameras of the orbit: `count` views spread over the elevation rings, azimuths evenly
    /// spaced within each ring and staggered between rings.
    pub fn cameras(&self) -> Result<Vec<Camera>> {
        let o = &self.cameras;
        let rings = o.elevations_deg.len();
        let centre = self.orbit_center();
        let mut cams = Vec::with_capacity(o.count);
        for i in 0..o.count {
            let ring = i % rings;
            let k = i / rings;
            let per_ring = o.count / rings + usize::from(ring < o.count % rings);
            let az = 2.0 * std::f64::consts::PI * (k as f64 + 0.5 * ring as f64 / rings as f64)
                / per_ring as f64;
            let el = o.elevations_deg[ring].to_radians();
            let eye = centre
                + Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * o.radius;
            cams.push(Camera::look_at(eye, centre, o.width, o.height, o.fov_deg)?);
        }
        Ok(cams)
    }
}
