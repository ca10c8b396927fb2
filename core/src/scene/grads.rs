//! Gradient buffers of every map parameter group.

use super::model::{SceneConfig, SceneError};
use crate::arena::{Arena, ArenaPlan};
use crate::encoding::HashGrid;

/// dL/d(parameters) for the hash table, the codebook and both networks, in the
/// layouts of the parameters themselves.
#[derive(Debug)]
pub struct ModelGrads<'a> {
    /// Hash table gradient.
    pub table: &'a mut [f32],
    /// Codebook gradient.
    pub codes: &'a mut [f32],
    /// SDF network gradient.
    pub sdf: &'a mut [f32],
    /// Colour network gradient.
    pub rgb: &'a mut [f32],
}

impl<'a> ModelGrads<'a> {
    /// Arena memory for one set of gradients.
    pub fn plan(config: &SceneConfig) -> Result<ArenaPlan, SceneError> {
        let (sdf, rgb) = config.network_specs()?;
        Ok(HashGrid::grad_plan(&config.query.grid)
            .with::<f32>(config.query.codebook.codes as usize * config.query.codebook.dim as usize)
            .with::<f32>(sdf.param_count())
            .with::<f32>(rgb.param_count()))
    }

    /// Zeroed gradients carved from `arena`.
    pub fn new(config: &SceneConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        let (sdf, rgb) = config.network_specs()?;
        let table = arena.alloc::<f32>(config.query.grid.param_count())?;
        let codes = arena.alloc::<f32>(
            config.query.codebook.codes as usize * config.query.codebook.dim as usize,
        )?;
        Ok(Self {
            table,
            codes,
            sdf: arena.alloc(sdf.param_count())?,
            rgb: arena.alloc(rgb.param_count())?,
        })
    }

    /// Sets every gradient to zero.
    pub fn zero(&mut self) {
        self.table.fill(0.0);
        self.codes.fill(0.0);
        self.sdf.fill(0.0);
        self.rgb.fill(0.0);
    }

    /// `self += other` (reduction of per-thread gradients).
    pub fn add(&mut self, other: &ModelGrads<'_>) {
        add_into(self.table, other.table);
        add_into(self.codes, other.codes);
        add_into(self.sdf, other.sdf);
        add_into(self.rgb, other.rgb);
    }
}

fn add_into(a: &mut [f32], b: &[f32]) {
    for (x, y) in a.iter_mut().zip(b) {
        *x += y;
    }
}
