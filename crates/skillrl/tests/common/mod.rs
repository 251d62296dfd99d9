//! Fixtures shared by the integration tests (each test crate uses some of them).
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::Path;

use skillrl::data::{Dataset, DatasetParts, Matrix};
use skillrl::nn::{ModuleMapper, Param, Tensor, TensorData};

/// Episodes of 12 rows with 3-D states and 2-D actions; actions are a smooth function of the
/// state so that skills are learnable.
pub fn smooth_dataset(episodes: usize) -> Dataset {
    let rows = 12 * episodes;
    let mut obs = Vec::new();
    let mut act = Vec::new();
    for t in 0..rows {
        let (e, k) = ((t / 12) as f32, (t % 12) as f32);
        obs.extend([0.1 * k, (e * 0.7).sin(), 0.05 * k * (e * 0.3).cos()]);
        act.extend([(0.3 * k + e).sin() * 0.5, (e * 0.9).cos() * 0.5]);
    }
    let timeouts = (0..rows).map(|t| t % 12 == 11).collect();
    Dataset::new(
        DatasetParts {
            observations: Some(Matrix::new(3, obs)),
            actions: Some(Matrix::new(2, act)),
            rewards: vec![0.0; rows],
            terminals: vec![false; rows],
            timeouts,
            ..Default::default()
        },
        Path::new("<test>"),
    )
    .unwrap()
}

/// Overwrites the float parameters named in `values` (by their checkpoint path).
pub struct SetParams {
    pub path: Vec<String>,
    pub values: HashMap<String, Vec<f32>>,
    pub set: usize,
}

impl ModuleMapper for SetParams {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        match self.values.get(&self.path.join(".")) {
            Some(v) => {
                self.set += 1;
                param.map(|t| Tensor::from_data(TensorData::new(v.clone(), t.dims()), &t.device()))
            }
            None => param,
        }
    }
}

/// `rows × cols` zeros with the given entries set.
pub fn matrix(rows: usize, cols: usize, entries: &[(usize, usize, f32)]) -> Vec<f32> {
    let mut m = vec![0.0; rows * cols];
    for &(r, c, v) in entries {
        m[r * cols + c] = v;
    }
    m
}
