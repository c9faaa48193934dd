//! Scene validation: fixtures, objects, support (`on`), separation, cameras, starts —
//! each error naming the file and field.

use anyhow::{anyhow, Result};
use nalgebra::Point3;
use parry3d_f64::query;

use super::{Body, Role, Scene, Shape};

impl Scene {
    /// Every object rests on the table top, or on the top of the object its `on` names, and
    /// stays on the table.
    fn validate_support(&self, what: &str, bodies: &[Body]) -> Result<()> {
        let (tx, ty) = (self.table.center, self.table.size);
        for (o, b) in self.objects.iter().zip(bodies) {
            let field = format!("objects.{}", b.name);
            let e = |msg: String| anyhow!("{what}: `{field}`: {msg}");
            let (lo, hi) = b.aabb();
            match &o.on {
                None => {
                    if lo.z < -1e-6 {
                        return Err(e(format!(
                            "reaches under the table top (lowest point z = {:.4} m)",
                            lo.z
                        )));
                    }
                    if lo.z > 1e-3 {
                        return Err(e(format!(
                            "floats {:.4} m above the table: its lowest point must rest at z = 0, or name what it rests on with `on`",
                            lo.z
                        )));
                    }
                }
                Some(under) => {
                    let Some(s) = bodies.iter().find(|s| &s.name == under) else {
                        let names: Vec<&str> = bodies.iter().map(|b| b.name.as_str()).collect();
                        return Err(e(format!(
                            "`on: \"{under}\"` names no object (objects: {})",
                            names.join(", ")
                        )));
                    };
                    if s.name == b.name {
                        return Err(e("cannot rest on itself".into()));
                    }
                    let (slo, shi) = s.aabb();
                    if (lo.z - shi.z).abs() > 1e-3 {
                        return Err(e(format!(
                            "does not rest on `{under}`: its lowest point is at z = {:.4} m, the top of `{under}` at z = {:.4} m",
                            lo.z, shi.z
                        )));
                    }
                    let (cx, cy) = ((lo.x + hi.x) / 2.0, (lo.y + hi.y) / 2.0);
                    if cx < slo.x || cx > shi.x || cy < slo.y || cy > shi.y {
                        return Err(e(format!(
                            "its centre [{cx:.3}, {cy:.3}] is not over `{under}` (x {:.3}..{:.3}, y {:.3}..{:.3}): it would fall",
                            slo.x, shi.x, slo.y, shi.y
                        )));
                    }
                }
            }
            if lo.x < tx[0] - ty[0] / 2.0
                || hi.x > tx[0] + ty[0] / 2.0
                || lo.y < tx[1] - ty[1] / 2.0
                || hi.y > tx[1] + ty[1] / 2.0
            {
                return Err(e("is (partly) off the table".into()));
            }
        }
        Ok(())
    }

    /// No two objects overlap or touch, except an object and the one it rests on (which touch).
    fn validate_separation(&self, what: &str, bodies: &[Body]) -> Result<()> {
        for i in 0..bodies.len() {
            for j in i + 1..bodies.len() {
                let (a, b) = (&bodies[i], &bodies[j]);
                let (oa, ob) = (&self.objects[i], &self.objects[j]);
                let supported =
                    oa.on.as_deref() == Some(&b.name) || ob.on.as_deref() == Some(&a.name);
                let d = query::distance(
                    &a.shape_pose,
                    a.shape.as_ref(),
                    &b.shape_pose,
                    b.shape.as_ref(),
                )
                .map_err(|_| anyhow!("{what}: cannot test `{}` against `{}`", a.name, b.name))?;
                // Surfaces apart can still mean one inside the other (a mesh is tested by its
                // triangles): when they do not cross, one is inside the other iff a point of
                // its surface is.
                let nested =
                    d > 0.0 && (b.contains(&a.surface_point()) || a.contains(&b.surface_point()));
                let overlap = if supported {
                    // Resting means touching, not sinking in: the upper one's lowest point is
                    // not below the support's top.
                    let (upper, lower) = if oa.on.as_deref() == Some(&b.name) {
                        (a, b)
                    } else {
                        (b, a)
                    };
                    nested || upper.aabb().0.z < lower.aabb().1.z - 1e-3
                } else {
                    nested || d < 1e-4
                };
                if overlap {
                    return Err(anyhow!(
                        "{what}: `objects`: `{}` and `{}` overlap or touch (distance {:.4} m)",
                        a.name,
                        b.name,
                        d
                    ));
                }
            }
        }
        Ok(())
    }

    pub(super) fn validate(&self, what: &str, mesh: &dyn Fn(&str) -> Result<String>) -> Result<()> {
        let e = Fields { what };
        self.validate_fixtures(&e)?;
        self.validate_objects(&e)?;
        let bodies = self.bodies(mesh)?;
        self.validate_support(what, &bodies)?;
        self.validate_separation(what, &bodies)?;
        self.validate_cameras(&e, &bodies)?;
        self.validate_starts(&e)
    }

    /// The table, the robot base and the gripper: finite, positive sizes.
    fn validate_fixtures(&self, e: &Fields) -> Result<()> {
        e.finite("table.size", &self.table.size)?;
        e.finite("table.center", &self.table.center)?;
        if self.table.size.iter().any(|s| *s <= 0.0) || self.table.thickness <= 0.0 {
            return Err(e.err("table.size", "must be positive".into()));
        }
        e.finite("robot.position", &self.robot.position)?;
        let g = &self.gripper;
        if !(g.width > 0.0 && g.radius > 0.0 && g.tcp_offset >= 0.0)
            || ![g.width, g.radius, g.tcp_offset]
                .iter()
                .all(|x| x.is_finite())
        {
            return Err(e.err(
                "gripper",
                format!("width and radius must be positive, tcp_offset non-negative: {g:?}"),
            ));
        }
        Ok(())
    }

    /// Exactly one goal; unique, plain names; finite poses and colours; sizes of at least 0.1 mm.
    fn validate_objects(&self, e: &Fields) -> Result<()> {
        let goals: Vec<&str> = self
            .objects
            .iter()
            .filter(|o| o.role == Role::Goal)
            .map(|o| o.name.as_str())
            .collect();
        if goals.len() != 1 {
            return Err(e.err(
                "objects",
                format!(
                    "exactly one object must have role Goal, found {} ({})",
                    goals.len(),
                    goals.join(", ")
                ),
            ));
        }
        for (i, o) in self.objects.iter().enumerate() {
            let f = format!("objects[{i}] ({})", o.name);
            if o.name.is_empty()
                || !o
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                return Err(e.err(&f, "name must be non-empty letters, digits, _ or -".into()));
            }
            if self.objects[..i].iter().any(|p| p.name == o.name) {
                return Err(e.err(&f, format!("duplicate object name `{}`", o.name)));
            }
            e.finite(&format!("{f}.position"), &o.position)?;
            e.finite(&format!("{f}.colour"), &o.colour)?;
            if !o.yaw_deg.is_finite() {
                return Err(e.err(&format!("{f}.yaw_deg"), "not finite".into()));
            }
            let dims: Vec<f64> = match &o.shape {
                Shape::Box { size } => size.to_vec(),
                Shape::Cylinder { radius, height } => vec![*radius, *height],
                Shape::Sphere { radius } => vec![*radius],
                Shape::Mesh { scale, .. } => vec![*scale],
            };
            if dims.iter().any(|d| !d.is_finite() || *d <= 1e-4) {
                return Err(e.err(
                    &format!("{f}.shape"),
                    format!("sizes must be finite and at least 0.1 mm: {:?}", o.shape),
                ));
            }
        }
        Ok(())
    }

    /// A sane orbit, and every camera above the table, outside every object and seeing the goal.
    fn validate_cameras(&self, e: &Fields, bodies: &[Body]) -> Result<()> {
        let o = &self.cameras;
        if o.count == 0
            || o.elevations_deg.is_empty()
            || o.width == 0
            || o.height == 0
            || !(o.fov_deg > 1.0 && o.fov_deg < 170.0)
            || !(o.radius > 0.0)
        {
            return Err(e.err("cameras", "count, elevations, width, height must be non-empty/positive, fov_deg in (1, 170), radius positive".into()));
        }
        if !(o.near > 0.0 && o.far > o.near && o.far.is_finite()) {
            return Err(e.err(
                "cameras",
                format!("need 0 < near < far (near {}, far {})", o.near, o.far),
            ));
        }
        let goal_c = {
            let p = self.goal().position;
            Point3::new(p[0], p[1], p[2])
        };
        for (i, c) in self.cameras()?.iter().enumerate() {
            let p = c.position();
            if p.z <= 0.0 {
                return Err(e.err(
                    "cameras",
                    format!("camera {i} is at or below the table top (z = {:.3})", p.z),
                ));
            }
            if let Some(b) = bodies.iter().find(|b| b.contains(&p)) {
                return Err(e.err(
                    "cameras",
                    format!("camera {i} is inside object `{}`", b.name),
                ));
            }
            if !c.sees(&goal_c) {
                return Err(e.err(
                    "cameras",
                    format!("camera {i} does not see the goal `{}`", self.goal().name),
                ));
            }
        }
        Ok(())
    }

    /// A non-empty start region and at least one start.
    fn validate_starts(&self, e: &Fields) -> Result<()> {
        let s = &self.starts;
        e.finite("starts.region_min", &s.region_min)?;
        e.finite("starts.region_max", &s.region_max)?;
        if (0..3).any(|k| s.region_min[k] >= s.region_max[k]) {
            return Err(e.err(
                "starts",
                "region_min must be below region_max on every axis".into(),
            ));
        }
        if s.blocked + s.unblocked == 0 {
            return Err(e.err("starts", "ask for at least one start".into()));
        }
        Ok(())
    }
}

/// Errors naming the scene file and the field.
struct Fields<'a> {
    what: &'a str,
}

impl Fields<'_> {
    fn err(&self, field: &str, msg: String) -> anyhow::Error {
        anyhow!("{}: `{field}`: {msg}", self.what)
    }
    fn finite(&self, field: &str, xs: &[f64]) -> Result<()> {
        if xs.iter().any(|x| !x.is_finite()) {
            return Err(self.err(field, format!("non-finite value in {xs:?}")));
        }
        Ok(())
    }
}
