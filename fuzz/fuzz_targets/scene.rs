//! Scene files (and the OBJ meshes they name): the input is the scene text, optionally followed
//! by a NUL byte and the text every mesh path resolves to. Parsing, validation (overlaps, sizes)
//! and building the bodies never panic.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let (scene, mesh) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], Some(&data[i + 1..])),
        None => (data, None),
    };
    let (Ok(scene), Ok(mesh)) = (
        std::str::from_utf8(scene),
        mesh.map(std::str::from_utf8).transpose(),
    ) else {
        return;
    };
    let resolve = |p: &str| -> anyhow::Result<String> {
        match mesh {
            Some(m) if m.len() < 20_000 => Ok(m.to_string()),
            _ => anyhow::bail!("no mesh {p}"),
        }
    };
    if let Ok(s) = geom::scene::Scene::parse(scene, "fuzz.ron", &resolve) {
        let _ = s.bodies(&resolve);
    }
});
