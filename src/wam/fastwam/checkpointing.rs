//! Gradient checkpointing for the joint layers: the forward keeps only each layer's input
//! (both streams, detached), and the backward recomputes one layer at a time from its saved
//! input and back-propagates `⟨layer output, upstream gradient⟩`. Parameter gradients of every
//! segment are summed into one [`GradStore`]; the pre-layer part (`pre_dit`: patch/time/text
//! embeddings, proprio encoder, extra tokens) stays in the graph, so its gradient arrives through
//! every segment that reads it. Peak activation memory drops from all layers to one layer plus
//! the saved boundaries; the price is one extra forward of the layers.
//!
//! candle has no recompute hook inside `Tensor::backward`, so this runs as an explicit
//! segment-by-segment backward that returns the gradients instead of the usual single
//! `loss.backward()`.

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use super::{mot, FastWam, FastWamBatch, FlowDraws};
use crate::wam::{apply_extra_loss, ExtraActionTokens, ExtraLoss, Result};

/// One checkpointed training step.
#[derive(Debug)]
pub struct CheckpointedStep {
    /// Scalar: `λ_v·L_video + λ_a·L_action (+ extra loss)`.
    pub loss_total: Tensor,
    /// Scalar `λ_v·L_video`.
    pub loss_video: Tensor,
    /// Scalar `λ_a·L_action`.
    pub loss_action: Tensor,
    /// Scalar extra loss, when one was given.
    pub extra_loss: Option<Tensor>,
    /// `[B, T, a]`.
    pub pred_action: Tensor,
    /// Gradients of `loss_total` for every model parameter and every `extra_vars` entry.
    pub grads: GradStore,
}

fn accumulate(into: &mut GradStore, from: &GradStore, vars: &[Tensor]) -> candle_core::Result<()> {
    for v in vars {
        if let Some(g) = from.get(v) {
            let sum = match into.get(v) {
                Some(g0) => (g0 + g)?,
                None => g.clone(),
            };
            into.insert(v, sum);
        }
    }
    Ok(())
}

impl FastWam {
    /// [`FastWam::training_loss`] + backward with gradient checkpointing over the joint layers.
    /// `extra_vars` are tensors outside the model that need gradients (learnable queries, an
    /// alignment head); `extra_loss` reads the extra tokens' outputs. The gradients equal the
    /// plain `loss.backward()` ones up to float rounding.
    pub fn training_step_checkpointed(
        &self,
        batch: &FastWamBatch,
        draws: &FlowDraws,
        extra: Option<&ExtraActionTokens>,
        extra_vars: &[Var],
        extra_loss: Option<ExtraLoss>,
    ) -> Result<CheckpointedStep> {
        let (inp, tg) = self.prepare_training(batch, draws)?;
        let p = self.prepare(&inp, extra, None)?;
        let nh = self.cfg.video_dit_config.num_heads;
        let blocks: Vec<_> = self.video.blocks.iter().zip(&self.action.blocks).collect();
        let n = blocks.len();
        let mut vars: Vec<Tensor> = self
            .named_vars()
            .iter()
            .map(|(_, v)| v.as_tensor().clone())
            .collect();
        vars.extend(extra_vars.iter().map(|v| v.as_tensor().clone()));

        // forward: keep only each layer's (detached) input
        let mut bv = vec![p.vs.state.xs.clone()];
        let mut ba = vec![p.st_a.xs.clone()];
        {
            let mut v = p.vs.state.clone();
            let mut a = p.st_a.clone();
            for (vb, ab) in &blocks {
                v.xs = v.xs.detach();
                a.xs = a.xs.detach();
                mot::joint_layer(
                    vb,
                    ab,
                    &mut v,
                    &mut a,
                    p.mask.as_ref(),
                    p.cm.as_ref(),
                    nh,
                    false,
                )?;
                bv.push(v.xs.detach());
                ba.push(a.xs.detach());
            }
        }

        // heads + losses from the last boundary
        let xv = Var::from_tensor(&bv[n])?;
        let xa = Var::from_tensor(&ba[n])?;
        let mut vs_last = p.vs.clone();
        vs_last.state.xs = xv.as_tensor().clone();
        let mut a_last = p.st_a.clone();
        a_last.xs = xa.as_tensor().clone();
        let out = self.finish(&vs_last, &a_last, p.k)?;
        let (loss_video, loss_action) = self.stream_losses(&out, &inp, &tg)?;
        let mut loss_total = (&loss_video + &loss_action)?;
        let extra_l = apply_extra_loss(extra_loss, out.extra_hidden.as_ref())?;
        if let Some(e) = &extra_l {
            loss_total = (&loss_total + e)?;
        }
        let mut grads = loss_total.backward()?;
        let mut gv = grads.remove(xv.as_tensor());
        let mut ga = grads.remove(xa.as_tensor());

        // backward, one recomputed layer at a time
        for i in (0..n).rev() {
            let (vin, ain) = if i == 0 {
                (None, None)
            } else {
                (
                    Some(Var::from_tensor(&bv[i])?),
                    Some(Var::from_tensor(&ba[i])?),
                )
            };
            let mut v = p.vs.state.clone();
            let mut a = p.st_a.clone();
            v.xs = vin
                .as_ref()
                .map(|x| x.as_tensor().clone())
                .unwrap_or_else(|| bv[0].clone());
            a.xs = ain
                .as_ref()
                .map(|x| x.as_tensor().clone())
                .unwrap_or_else(|| ba[0].clone());
            let (vb, ab) = blocks[i];
            mot::joint_layer(
                vb,
                ab,
                &mut v,
                &mut a,
                p.mask.as_ref(),
                p.cm.as_ref(),
                nh,
                false,
            )?;
            let mut terms = vec![];
            if let Some(g) = &gv {
                terms.push((&v.xs * g)?.sum_all()?);
            }
            if let Some(g) = &ga {
                terms.push((&a.xs * g)?.sum_all()?);
            }
            if terms.is_empty() {
                break;
            }
            let obj = terms
                .into_iter()
                .reduce(|x, y| (x + y).expect("scalar add"))
                .expect("non-empty");
            let g = obj.backward()?;
            accumulate(&mut grads, &g, &vars)?;
            if let (Some(xv), Some(xa)) = (&vin, &ain) {
                gv = g.get(xv.as_tensor()).cloned();
                ga = g.get(xa.as_tensor()).cloned();
            }
        }
        Ok(CheckpointedStep {
            loss_total: loss_total.detach(),
            loss_video: loss_video.detach(),
            loss_action: loss_action.detach(),
            extra_loss: extra_l.map(|e| e.detach()),
            pred_action: out.pred_action.detach(),
            grads,
        })
    }
}
