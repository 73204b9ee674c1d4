//! The golden splatting scenes of tools/gsplat_golden.py (tests/fixtures/gsplat): inputs
//! and gsplat 1.5.3's outputs.

use unitedvln::render::splat::{Gaussians, SplatCamera, SplatSettings};

pub struct Case {
    pub meta: serde_json::Value,
    pub arrays: std::collections::BTreeMap<String, Vec<f32>>,
}

pub fn load(name: &str) -> Case {
    load_from("gsplat", name)
}

/// A case of another fixture directory under tests/fixtures (same format).
pub fn load_from(fixtures: &str, name: &str) -> Case {
    let dir = format!("{}/tests/fixtures/{fixtures}", env!("CARGO_MANIFEST_DIR"));
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(format!("{dir}/{name}.json")).unwrap()).unwrap();
    let bytes = std::fs::read(format!("{dir}/{name}.bin")).unwrap();
    let mut arrays = std::collections::BTreeMap::new();
    let mut off = 0;
    for a in meta["arrays"].as_array().unwrap() {
        let n = a["count"].as_u64().unwrap() as usize;
        let v: Vec<f32> =
            bytes[off..off + 4 * n].chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        off += 4 * n;
        arrays.insert(a["name"].as_str().unwrap().to_string(), v);
    }
    assert_eq!(off, bytes.len());
    Case { meta, arrays }
}

impl Case {
    pub fn a(&self, k: &str) -> &[f32] {
        &self.arrays[k]
    }
    pub fn u(&self, k: &str) -> u32 {
        self.meta[k].as_u64().unwrap() as u32
    }
    pub fn f(&self, k: &str) -> f32 {
        self.meta[k].as_f64().unwrap() as f32
    }
    pub fn gaussians(&self) -> Gaussians {
        let n = self.u("n") as usize;
        let ch = self.u("channels") as usize;
        let m = self.a("means");
        let q = self.a("quats");
        let s = self.a("scales");
        Gaussians {
            means: (0..n).map(|i| [m[3 * i], m[3 * i + 1], m[3 * i + 2]]).collect(),
            quats: (0..n).map(|i| [q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]]).collect(),
            scales: (0..n).map(|i| [s[3 * i], s[3 * i + 1], s[3 * i + 2]]).collect(),
            opacities: self.a("opacities").to_vec(),
            features: self.a("colors").to_vec(),
            channels: ch,
        }
    }
    pub fn cameras(&self) -> Vec<SplatCamera> {
        let v = self.a("viewmats");
        (0..self.u("cameras") as usize)
            .map(|c| {
                let m = &v[16 * c..16 * c + 16];
                SplatCamera {
                    rotation: [[m[0], m[1], m[2]], [m[4], m[5], m[6]], [m[8], m[9], m[10]]],
                    translation: [m[3], m[7], m[11]],
                    fx: self.f("fx"),
                    fy: self.f("fy"),
                    cx: self.f("cx"),
                    cy: self.f("cy"),
                    width: self.u("width"),
                    height: self.u("height"),
                }
            })
            .collect()
    }
    pub fn settings(&self) -> SplatSettings {
        SplatSettings {
            alpha_max: self.f("alpha_max"),
            background: self.a("background").to_vec(),
            ..SplatSettings::default()
        }
    }
}
