//! The checks of a schema's encoder declarations that need no model file (the engine
//! runs the models at CreateMap, `encode::Encoders::check`).

use super::{check_name, check_string};
use crate::model::{Invalid, Limits, MapSchema};

impl MapSchema {
    /// The encoder declarations on their own (the models are checked by the engine).
    pub(super) fn validate_encoders(&self, limits: &Limits) -> Result<(), Invalid> {
        const MAX_ENCODERS: usize = 8;
        const MAX_SIDE: usize = 4096;
        if self.encoders.len() > MAX_ENCODERS {
            return Err(Invalid::new(
                "schema.encoders",
                format!("has {}, the limit is {MAX_ENCODERS}", self.encoders.len()),
            ));
        }
        for (i, e) in self.encoders.iter().enumerate() {
            let f = |name: &str| format!("schema.encoders[{i}].{name}");
            check_name(&f("name"), &e.name, limits.max_name_len)?;
            if self.encoders[..i].iter().any(|o| o.name == e.name) {
                return Err(Invalid::new(f("name"), format!("encoder {:?} is declared twice", e.name)));
            }
            crate::encode::model_path(std::path::Path::new(""), &e.model).map_err(|r| Invalid::new(f("model"), r))?;
            // ONNX tensor names as exporters write them ("/backbone/layernorm/Add_1_output_0").
            for (name, v) in [("input", &e.input), ("output", &e.output)] {
                check_string(&f(name), v, limits)?;
                if v.is_empty() || v.chars().any(char::is_control) {
                    return Err(Invalid::new(
                        f(name),
                        "must be the model's tensor name (not empty, no control characters)",
                    ));
                }
            }
            for (name, side) in [("width", e.width), ("height", e.height)] {
                if side == 0 || side > MAX_SIDE {
                    return Err(Invalid::new(f(name), format!("is {side}; must be in 1..={MAX_SIDE}")));
                }
            }
            for (name, v) in [("mean", &e.mean), ("std", &e.std)] {
                if !(v.is_empty() || v.len() == 3) || v.iter().any(|x| !x.is_finite()) {
                    return Err(Invalid::new(f(name), "must be empty or 3 finite values (R, G, B)"));
                }
            }
            if e.std.contains(&0.0) {
                return Err(Invalid::new(f("std"), "must not contain 0"));
            }
            if !self.channels.iter().any(|c| c.encoder == e.name) && !e.local_features {
                return Err(Invalid::new(
                    f("name"),
                    format!("encoder {:?} fills no channel and no local features", e.name),
                ));
            }
        }
        if let Some((i, _)) = self.encoders.iter().enumerate().filter(|(_, e)| e.local_features).nth(1) {
            return Err(Invalid::new(
                format!("schema.encoders[{i}].local_features"),
                "only one encoder may fill the vision features",
            ));
        }
        if let Some((i, _)) = self.encoders.iter().enumerate().find(|(_, e)| e.local_features) {
            if self.vision.descriptor_dim == 0 || self.vision.keypoint_dim != 2 {
                return Err(Invalid::new(
                    format!("schema.encoders[{i}].local_features"),
                    "needs a vision schema with descriptor_dim = the model's token width and keypoint_dim 2",
                ));
            }
        }
        for (j, c) in self.channels.iter().enumerate() {
            if !c.encoder.is_empty() && self.encoder(&c.encoder).is_none() {
                return Err(Invalid::new(
                    format!("schema.channels[{j}].encoder"),
                    format!("names {:?}, which schema.encoders does not declare", c.encoder),
                ));
            }
        }
        Ok(())
    }
}
