//! Box regression loss of SPEC §6: `L = w_giou·mean(1 − GIoU) + w_l1·mean|pred − gt|` on normalised
//! search-crop boxes, with the prediction's (cx, cy, w, h) turned into corners and the ground truth's
//! (x, y, w, h) turned into corners and clamped to [0, 1].
//!
//! The semantics follow the authors' OSTrack-derived actor: GIoU is only defined when every predicted box of the
//! batch has ordered corners (x2 ≥ x1, y2 ≥ y1). When one does not, the authors' code catches the failed check and
//! sets the GIoU term (and the logged IoU) of the whole batch to zero, so only L1 trains that step — L1 is what
//! untangles a randomly initialised corner head's swapped corners. We do the same, explicitly, which keeps the
//! loss finite. The two divisions are also guarded against a zero denominator (two zero-area boxes at one point),
//! a case the authors' code turns into NaN.

use candle_core::{DType, Tensor, D};
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// Denominators below this are treated as zero; far below any box area a 256-pixel crop can express
/// (one pixel is 1.5e-5 of the normalised area).
const MIN_AREA: f64 = 1e-12;

/// Weights of the two terms; the paper's are 2 and 5.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    pub giou: f64,
    pub l1: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self { giou: 2.0, l1: 5.0 }
    }
}

/// `(..., 4)` centre/size boxes to corners.
pub fn box_cxcywh_to_xyxy(boxes: &Tensor) -> Result<Tensor> {
    check_last_dim(boxes, "box_cxcywh_to_xyxy")?;
    let centre = boxes.narrow(D::Minus1, 0, 2)?;
    let half = (boxes.narrow(D::Minus1, 2, 2)? * 0.5)?;
    Ok(Tensor::cat(
        &[(&centre - &half)?, (&centre + &half)?],
        D::Minus1,
    )?)
}

/// `(..., 4)` corner/size boxes to corners.
pub fn box_xywh_to_xyxy(boxes: &Tensor) -> Result<Tensor> {
    check_last_dim(boxes, "box_xywh_to_xyxy")?;
    let corner = boxes.narrow(D::Minus1, 0, 2)?;
    let size = boxes.narrow(D::Minus1, 2, 2)?;
    Ok(Tensor::cat(
        &[corner.clone(), (&corner + &size)?],
        D::Minus1,
    )?)
}

/// `(..., 4)` corners to centre/size boxes.
pub fn box_xyxy_to_cxcywh(boxes: &Tensor) -> Result<Tensor> {
    check_last_dim(boxes, "box_xyxy_to_cxcywh")?;
    let lt = boxes.narrow(D::Minus1, 0, 2)?;
    let rb = boxes.narrow(D::Minus1, 2, 2)?;
    Ok(Tensor::cat(
        &[((&lt + &rb)? * 0.5)?, (&rb - &lt)?],
        D::Minus1,
    )?)
}

fn check_last_dim(boxes: &Tensor, what: &str) -> Result<()> {
    match boxes.dims().last() {
        Some(4) => Ok(()),
        _ => Err(TrainError::Usage(format!(
            "{what}: boxes must have a last dimension of 4, got shape {:?}",
            boxes.dims()
        ))),
    }
}

/// Product of the two columns of an `(N, 2)` tensor, as `(N,)`.
fn column_product(wh: &Tensor) -> Result<Tensor> {
    Ok((wh.narrow(1, 0, 1)? * wh.narrow(1, 1, 1)?)?.squeeze(1)?)
}

/// Whether any `(N, 4)` corner box has x2 < x1 or y2 < y1 (or a NaN coordinate, which fails the same check).
pub fn any_degenerate(boxes_xyxy: &Tensor) -> Result<bool> {
    let lt = boxes_xyxy.narrow(1, 0, 2)?;
    let rb = boxes_xyxy.narrow(1, 2, 2)?;
    let ordered = rb
        .ge(&lt)?
        .to_dtype(DType::U32)?
        .min_all()?
        .to_scalar::<u32>()?;
    Ok(ordered == 0)
}

/// Generalised IoU and IoU of matched `(N, 4)` corner boxes, each `(N,)`.
///
/// Areas are signed `(x2 − x1)·(y2 − y1)` as in the reference; callers that need a meaningful value check
/// [`any_degenerate`] first.
pub fn generalized_box_iou(a: &Tensor, b: &Tensor) -> Result<(Tensor, Tensor)> {
    if a.dims() != b.dims() || a.rank() != 2 || a.dim(1)? != 4 {
        return Err(TrainError::Usage(format!(
            "generalized_box_iou: expected two (N, 4) boxes, got {:?} and {:?}",
            a.dims(),
            b.dims()
        )));
    }
    let (a_lt, a_rb) = (a.narrow(1, 0, 2)?, a.narrow(1, 2, 2)?);
    let (b_lt, b_rb) = (b.narrow(1, 0, 2)?, b.narrow(1, 2, 2)?);
    let area_a = column_product(&(&a_rb - &a_lt)?)?;
    let area_b = column_product(&(&b_rb - &b_lt)?)?;

    let inter_wh = (a_rb.minimum(&b_rb)? - a_lt.maximum(&b_lt)?)?.maximum(0.0)?;
    let inter = column_product(&inter_wh)?;
    let union = ((&area_a + &area_b)? - &inter)?;
    let iou = inter.div(&union.maximum(MIN_AREA)?)?;

    let hull_wh = (a_rb.maximum(&b_rb)? - a_lt.minimum(&b_lt)?)?.maximum(0.0)?;
    let hull = column_product(&hull_wh)?;
    let giou = (&iou - (&hull - &union)?.div(&hull.maximum(MIN_AREA)?)?)?;
    Ok((giou, iou))
}

/// The loss of one batch, as tensors (for backward) and the inputs they came from.
#[derive(Debug, Clone)]
pub struct BoxLoss {
    /// `w_giou·giou + w_l1·l1`, a scalar.
    pub total: Tensor,
    /// `mean(1 − GIoU)`, a scalar; zero when [`BoxLoss::degenerate`].
    pub giou: Tensor,
    /// `mean|pred − gt|` over all corner coordinates, a scalar.
    pub l1: Tensor,
    /// Per-box IoU `(N,)`; zeros when [`BoxLoss::degenerate`].
    pub iou: Tensor,
    /// Predicted corners `(N, 4)`.
    pub pred_xyxy: Tensor,
    /// Ground-truth corners after clamping `(N, 4)`.
    pub gt_xyxy: Tensor,
    /// Some predicted box had unordered corners, so the GIoU term was dropped for this batch.
    pub degenerate: bool,
}

/// Host copies of a [`BoxLoss`], for logging.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    pub total: f64,
    pub giou: f64,
    pub l1: f64,
    pub mean_iou: f64,
    pub degenerate: bool,
}

impl BoxLoss {
    pub fn values(&self) -> Result<LossValues> {
        Ok(LossValues {
            total: self.total.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            giou: self.giou.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            l1: self.l1.to_dtype(DType::F64)?.to_scalar::<f64>()?,
            mean_iou: self
                .iou
                .to_dtype(DType::F64)?
                .mean_all()?
                .to_scalar::<f64>()?,
            degenerate: self.degenerate,
        })
    }
}

/// SPEC §6 loss of predicted `(B, Q, 4)` or `(B, 4)` normalised (cx, cy, w, h) against `(B, 4)` ground-truth
/// (x, y, w, h), each prediction of a sample compared with that sample's box.
pub fn box_loss(pred_cxcywh: &Tensor, gt_xywh: &Tensor, weights: LossWeights) -> Result<BoxLoss> {
    let batch = gt_xywh.dim(0)?;
    if gt_xywh.dims() != [batch, 4] {
        return Err(TrainError::Usage(format!(
            "box_loss: ground truth must be (B, 4), got {:?}",
            gt_xywh.dims()
        )));
    }
    let queries = match pred_cxcywh.dims() {
        [b, 4] if *b == batch => 1,
        [b, q, 4] if *b == batch => *q,
        other => {
            return Err(TrainError::Usage(format!(
                "box_loss: predictions must be (B, 4) or (B, Q, 4) with B = {batch}, got {other:?}"
            )))
        }
    };
    let pred_xyxy = box_cxcywh_to_xyxy(pred_cxcywh)?.reshape((batch * queries, 4))?;
    let gt_xyxy = box_xywh_to_xyxy(&gt_xywh.to_dtype(pred_xyxy.dtype())?)?
        .unsqueeze(1)?
        .repeat((1, queries, 1))?
        .reshape((batch * queries, 4))?
        .clamp(0.0, 1.0)?
        .detach();

    let degenerate = any_degenerate(&pred_xyxy)?;
    let (giou, iou) = if degenerate {
        let zero = Tensor::zeros((), pred_xyxy.dtype(), pred_xyxy.device())?;
        (
            zero,
            Tensor::zeros(batch * queries, pred_xyxy.dtype(), pred_xyxy.device())?,
        )
    } else {
        let (giou, iou) = generalized_box_iou(&pred_xyxy, &gt_xyxy)?;
        (giou.affine(-1.0, 1.0)?.mean_all()?, iou.detach())
    };
    let l1 = (&pred_xyxy - &gt_xyxy)?.abs()?.mean_all()?;
    let total = ((&giou * weights.giou)? + (&l1 * weights.l1)?)?;
    Ok(BoxLoss {
        total,
        giou,
        l1,
        iou,
        pred_xyxy,
        gt_xyxy,
        degenerate,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn t2(rows: &[[f32; 4]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (rows.len(), 4), &Device::Cpu).unwrap()
    }

    fn v1(t: &Tensor) -> Vec<f32> {
        t.to_vec1::<f32>().unwrap()
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn conversions_round_trip() {
        let cxcywh = t2(&[[0.5, 0.4, 0.2, 0.6], [0.1, 0.9, -0.2, 0.0]]);
        let xyxy = box_cxcywh_to_xyxy(&cxcywh).unwrap();
        for (got, want) in xyxy.to_vec2::<f32>().unwrap()[0]
            .iter()
            .zip([0.4, 0.1, 0.6, 0.7])
        {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        let back = box_xyxy_to_cxcywh(&xyxy).unwrap();
        let diff = (back - &cxcywh)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(diff < 1e-6);
        let xywh = t2(&[[0.3, 0.35, 0.25, 0.2]]);
        assert_eq!(
            box_xywh_to_xyxy(&xywh).unwrap().to_vec2::<f32>().unwrap()[0],
            [0.3, 0.35, 0.55, 0.55]
        );
        assert!(
            box_cxcywh_to_xyxy(&Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap()).is_err()
        );
    }

    #[test]
    fn giou_hand_cases() {
        // 1: identical boxes. 2: a 0.2×0.2 box and the same box shifted by half its width:
        // inter 0.02, union 0.06, hull 0.3×0.2 = 0.06 -> IoU = GIoU = 1/3.
        // 3: disjoint unit-area-0.01 boxes [0,0.1]² and [0.3,0.4]²: IoU 0, hull 0.16, union 0.02
        // -> GIoU = -(0.16 - 0.02)/0.16 = -0.875.
        // 4: box inside box: [0.2,0.6]² and [0.3,0.4]²: IoU = 0.01/0.16 = 0.0625 = GIoU (hull = union).
        let a = t2(&[
            [0.1, 0.1, 0.5, 0.5],
            [0.2, 0.2, 0.4, 0.4],
            [0.0, 0.0, 0.1, 0.1],
            [0.2, 0.2, 0.6, 0.6],
        ]);
        let b = t2(&[
            [0.1, 0.1, 0.5, 0.5],
            [0.3, 0.2, 0.5, 0.4],
            [0.3, 0.3, 0.4, 0.4],
            [0.3, 0.3, 0.4, 0.4],
        ]);
        let (giou, iou) = generalized_box_iou(&a, &b).unwrap();
        let expect_iou = [1.0, 1.0 / 3.0, 0.0, 0.0625];
        let expect_giou = [1.0, 1.0 / 3.0, -0.875, 0.0625];
        for (i, (g, u)) in v1(&giou).iter().zip(v1(&iou)).enumerate() {
            assert!(close(*g as f64, expect_giou[i], 1e-6), "giou[{i}] = {g}");
            assert!(close(u as f64, expect_iou[i], 1e-6), "iou[{i}] = {u}");
        }
    }

    #[test]
    fn loss_matches_hand_computation() {
        // pred (cx,cy,w,h) = (0.3,0.3,0.2,0.2) -> [0.2,0.2,0.4,0.4]; gt xywh (0.3,0.2,0.2,0.2) -> [0.3,0.2,0.5,0.4].
        // GIoU 1/3 -> giou term 2/3; |diff| = (0.1, 0, 0.1, 0) -> l1 0.05; total 2·2/3 + 5·0.05.
        let pred = Tensor::from_vec(vec![0.3f32, 0.3, 0.2, 0.2], (1, 1, 4), &Device::Cpu).unwrap();
        let gt = t2(&[[0.3, 0.2, 0.2, 0.2]]);
        let loss = box_loss(&pred, &gt, LossWeights::default()).unwrap();
        let v = loss.values().unwrap();
        assert!(!v.degenerate);
        assert!(close(v.giou, 2.0 / 3.0, 1e-6), "{v:?}");
        assert!(close(v.l1, 0.05, 1e-6), "{v:?}");
        assert!(close(v.total, 4.0 / 3.0 + 0.25, 1e-6), "{v:?}");
        assert!(close(v.mean_iou, 1.0 / 3.0, 1e-6), "{v:?}");
    }

    #[test]
    fn ground_truth_is_clamped_to_the_crop() {
        // gt xywh (-0.2, 0.9, 0.5, 0.3) -> corners (-0.2, 0.9, 0.3, 1.2) -> clamped (0, 0.9, 0.3, 1).
        let pred = t2(&[[0.15, 0.95, 0.3, 0.1]]);
        let gt = t2(&[[-0.2, 0.9, 0.5, 0.3]]);
        let loss = box_loss(&pred, &gt, LossWeights::default()).unwrap();
        assert_eq!(
            loss.gt_xyxy.to_vec2::<f32>().unwrap()[0],
            [0.0, 0.9, 0.3, 1.0]
        );
        let v = loss.values().unwrap();
        assert!(
            close(v.mean_iou, 1.0, 1e-5) && close(v.giou, 0.0, 1e-5) && v.l1 < 1e-6,
            "{v:?}"
        );
    }

    #[test]
    fn disjoint_boxes_give_finite_loss_and_gradients_toward_the_target() {
        let pred = Var::from_tensor(&t2(&[[0.05, 0.05, 0.1, 0.1]])).unwrap();
        let gt = t2(&[[0.3, 0.3, 0.1, 0.1]]);
        let loss = box_loss(pred.as_tensor(), &gt, LossWeights { giou: 1.0, l1: 0.0 }).unwrap();
        let v = loss.values().unwrap();
        // GIoU -0.875 as in the hand case above -> 1 - GIoU = 1.875.
        assert!(
            close(v.giou, 1.875, 1e-6) && close(v.mean_iou, 0.0, 1e-7),
            "{v:?}"
        );
        let grads = loss.total.backward().unwrap();
        let g = grads
            .get(pred.as_tensor())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap()[0]
            .clone();
        assert!(g.iter().all(|x| x.is_finite()));
        // Moving the centre toward the target lowers the loss: the gradient points away from it.
        assert!(g[0] < 0.0 && g[1] < 0.0, "{g:?}");
    }

    #[test]
    fn degenerate_prediction_drops_giou_and_stays_finite() {
        // Second prediction has a negative width: the batch's GIoU term is zero, L1 still trains both boxes.
        let pred = Var::from_tensor(&t2(&[[0.5, 0.5, 0.2, 0.2], [0.5, 0.5, -0.2, 0.2]])).unwrap();
        let gt = t2(&[[0.4, 0.4, 0.2, 0.2], [0.4, 0.4, 0.2, 0.2]]);
        let loss = box_loss(pred.as_tensor(), &gt, LossWeights::default()).unwrap();
        let v = loss.values().unwrap();
        assert!(v.degenerate && v.giou == 0.0 && v.mean_iou == 0.0, "{v:?}");
        // L1: box 1 exact (0); box 2 corners (0.6,0.4,0.4,0.6) vs (0.4,0.4,0.6,0.6): mean of (0.2,0,0.2,0)/8.
        assert!(close(v.l1, 0.05, 1e-6), "{v:?}");
        assert!(close(v.total, 0.25, 1e-6), "{v:?}");
        let grads = loss.total.backward().unwrap();
        let g = grads
            .get(pred.as_tensor())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!(g.iter().flatten().all(|x| x.is_finite()));
        // d l1 / d w of box 2: x1 = cx - w/2 is too large (+), x2 too small (-): both say grow w.
        assert!(g[1][2] < 0.0, "{g:?}");
    }

    #[test]
    fn zero_area_boxes_do_not_make_nan() {
        // A zero-size prediction on a zero-size (fully clamped) target at the same point: 0/0 in the reference.
        let pred = Var::from_tensor(&t2(&[[1.0, 1.0, 0.0, 0.0]])).unwrap();
        let gt = t2(&[[1.2, 1.3, 0.1, 0.1]]);
        let loss = box_loss(pred.as_tensor(), &gt, LossWeights::default()).unwrap();
        let v = loss.values().unwrap();
        assert!(
            v.total.is_finite() && v.giou.is_finite() && v.mean_iou.is_finite(),
            "{v:?}"
        );
        let grads = loss.total.backward().unwrap();
        let g = grads
            .get(pred.as_tensor())
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!(g.iter().flatten().all(|x| x.is_finite()), "{g:?}");
    }

    #[test]
    fn shape_errors_are_reported() {
        let gt = t2(&[[0.3, 0.2, 0.2, 0.2]]);
        let bad = Tensor::zeros((2, 1, 4), DType::F32, &Device::Cpu).unwrap();
        let err = box_loss(&bad, &gt, LossWeights::default())
            .unwrap_err()
            .to_string();
        assert!(err.contains("B = 1"), "{err}");
    }
}
