//! Adam whose moments are part of the checkpoint: a resumed run continues
//! with the optimiser state it stopped with instead of restarting the
//! moment estimates (which, with bias correction starting over, makes the
//! first steps after a resume as large as the very first steps of a run).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarMap;

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPSILON: f64 = 1e-8;
/// Name of the step counter in the state file.
const STEPS_KEY: &str = "adam.steps";

/// Adam (no weight decay) over variables of a [`VarMap`].
pub struct Adam {
    /// Variables by name, sorted, with their first and second moments.
    slots: Vec<Slot>,
    /// Updates applied (the bias-correction exponent).
    steps: u64,
    /// Step size.
    pub learning_rate: f64,
}

struct Slot {
    name: String,
    var: Var,
    first: Tensor,
    second: Tensor,
}

impl Adam {
    /// Fresh moments for the variables of `varmap` whose names `trained`
    /// accepts (the others stay as they are).
    pub fn new(
        varmap: &VarMap,
        learning_rate: f64,
        trained: impl Fn(&str) -> bool,
    ) -> Result<Adam> {
        let data = varmap.data().lock().expect("variable map lock");
        let mut names: Vec<&String> = data.keys().filter(|name| trained(name)).collect();
        names.sort();
        let slots = names
            .into_iter()
            .map(|name| {
                let var = data[name].clone();
                let zeros = var.zeros_like()?;
                Ok(Slot {
                    name: name.clone(),
                    first: zeros.clone(),
                    second: zeros,
                    var,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Adam {
            slots,
            steps: 0,
            learning_rate,
        })
    }

    /// Updates applied so far (restored by [`Adam::load`]).
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update from `grads`; variables without a gradient keep their
    /// values and moments.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.steps += 1;
        let exponent = i32::try_from(self.steps).unwrap_or(i32::MAX);
        let first_scale = 1.0 / (1.0 - BETA1.powi(exponent));
        let second_scale = 1.0 / (1.0 - BETA2.powi(exponent));
        for slot in &mut self.slots {
            let Some(grad) = grads.get(&slot.var) else {
                continue;
            };
            // Detached: the gradients carry their backward graph, which the
            // moments would otherwise keep alive from step to step.
            slot.first = ((&slot.first * BETA1)? + (grad * (1.0 - BETA1))?)?.detach();
            slot.second = ((&slot.second * BETA2)? + (grad.sqr()? * (1.0 - BETA2))?)?.detach();
            let direction = ((&slot.first * first_scale)?
                / ((&slot.second * second_scale)?.sqrt()? + EPSILON)?)?;
            slot.var
                .set(&(slot.var.as_tensor() - (direction * self.learning_rate)?)?)?;
        }
        Ok(())
    }

    /// Writes the moments and the step counter.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for slot in &self.slots {
            tensors.insert(format!("first.{}", slot.name), slot.first.clone());
            tensors.insert(format!("second.{}", slot.name), slot.second.clone());
        }
        tensors.insert(
            STEPS_KEY.to_string(),
            Tensor::new(&[self.steps as i64], &Device::Cpu)?,
        );
        candle_core::safetensors::save(&tensors, path)
            .with_context(|| format!("writing optimiser state {}", path.display()))
    }

    /// Restores the moments and step counter written by [`Adam::save`]; a
    /// moment missing from the file or of another shape is an error naming it.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let context = || format!("optimiser state {}", path.display());
        let device = self
            .slots
            .first()
            .map_or(Device::Cpu, |slot| slot.var.device().clone());
        let mut tensors = candle_core::safetensors::load(path, &device).with_context(context)?;
        let steps = tensors
            .remove(STEPS_KEY)
            .with_context(|| format!("{}: no `{STEPS_KEY}`", context()))?
            .to_dtype(DType::I64)?
            .to_vec1::<i64>()?;
        self.steps = match steps.as_slice() {
            [steps] if *steps >= 0 => *steps as u64,
            other => bail!("{}: `{STEPS_KEY}` is {other:?}", context()),
        };
        for slot in &mut self.slots {
            for (kind, moment) in [("first", &mut slot.first), ("second", &mut slot.second)] {
                let key = format!("{kind}.{}", slot.name);
                let stored = tensors
                    .remove(&key)
                    .with_context(|| format!("{}: no `{key}`", context()))?;
                if stored.shape() != slot.var.shape() {
                    bail!(
                        "{}: `{key}` has shape {:?}, the variable {:?}",
                        context(),
                        stored.dims(),
                        slot.var.dims()
                    );
                }
                *moment = stored;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::Init;

    /// Minimising (x − 3)² from x = 0: each step moves by about the learning
    /// rate while the gradient's sign holds (Adam's normalised step).
    #[test]
    fn steps_are_normalised_and_state_round_trips() -> Result<()> {
        let varmap = VarMap::new();
        varmap.get((1,), "x", Init::Const(0.0), DType::F32, &Device::Cpu)?;
        let x = varmap.data().lock().expect("variable map lock")["x"].clone();
        let mut adam = Adam::new(&varmap, 0.1, |_| true)?;
        let loss = |x: &Var| -> Result<GradStore> {
            Ok((x.as_tensor() - 3.0)?.sqr()?.sum_all()?.backward()?)
        };
        for _ in 0..3 {
            adam.step(&loss(&x)?)?;
        }
        let value = x.to_vec1::<f32>()?[0];
        assert!((value - 0.3).abs() < 1e-3, "x = {value}");

        let dir = tempfile::tempdir()?;
        let path = dir.path().join("adam.safetensors");
        adam.save(&path)?;
        let mut restored = Adam::new(&varmap, 0.1, |_| true)?;
        restored.load(&path)?;
        assert_eq!(restored.steps(), 3);
        let grads = loss(&x)?;
        adam.step(&grads)?;
        let continued = x.to_vec1::<f32>()?[0];
        x.set(&Tensor::new(&[value], &Device::Cpu)?)?;
        restored.step(&grads)?;
        assert_eq!(x.to_vec1::<f32>()?[0], continued);
        Ok(())
    }
}
