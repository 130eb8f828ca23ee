//! What an H.264 stream's sequence parameter set (H.264 §7.3.2.1.1 and Annex E.1.1) says about its pictures:
//! profile, chroma format, bit depth, frame or field coding, and the VUI's colour description. OpenH264 reports
//! none of it, yet it decodes only 8-bit 4:2:0 (and 4:0:0) progressive streams and the YUV → RGB conversion
//! depends on the declared matrix and range, so the SPS is read here up to the VUI's `video_signal_type`.

use crate::color::{ColorSpace, Matrix};

/// Reads bits most-significant first from an RBSP (emulation-prevention bytes already removed).
struct BitReader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> BitReader<'a> {
    fn new(data: &'a [u8]) -> Self {
        Self { data, pos: 0 }
    }

    fn bit(&mut self) -> Option<u32> {
        let byte = *self.data.get(self.pos / 8)?;
        let b = (byte >> (7 - self.pos % 8)) & 1;
        self.pos += 1;
        Some(b as u32)
    }

    fn bits(&mut self, n: u32) -> Option<u32> {
        let mut v = 0;
        for _ in 0..n {
            v = (v << 1) | self.bit()?;
        }
        Some(v)
    }

    /// Unsigned Exp-Golomb code `ue(v)`.
    fn ue(&mut self) -> Option<u32> {
        let mut zeros = 0;
        while self.bit()? == 0 {
            zeros += 1;
            if zeros > 31 {
                return None;
            }
        }
        Some((1u32 << zeros) - 1 + self.bits(zeros)?)
    }

    /// Signed Exp-Golomb code `se(v)`.
    fn se(&mut self) -> Option<i32> {
        let k = self.ue()? as i64;
        Some(if k % 2 == 1 {
            ((k + 1) / 2) as i32
        } else {
            (-(k / 2)) as i32
        })
    }
}

/// The NAL payload without its emulation-prevention bytes (`00 00 03` → `00 00`).
pub fn unescape_rbsp(nal: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(nal.len());
    let mut zeros = 0;
    for &b in nal {
        if zeros >= 2 && b == 3 {
            zeros = 0;
            continue;
        }
        zeros = if b == 0 { zeros + 1 } else { 0 };
        out.push(b);
    }
    out
}

fn skip_scaling_list(r: &mut BitReader, size: usize) -> Option<()> {
    let (mut last, mut next) = (8i32, 8i32);
    for _ in 0..size {
        if next != 0 {
            let delta = r.se()?;
            next = (last + delta + 256) % 256;
        }
        if next != 0 {
            last = next;
        }
    }
    Some(())
}

/// What the SPS says about colour: matrix and range as declared, `None` where the stream leaves them out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SignalType {
    /// `matrix_coefficients` (Annex E table E-5) when `colour_description_present_flag` is set.
    pub matrix_coefficients: Option<u8>,
    /// `video_full_range_flag` when `video_signal_type_present_flag` is set.
    pub full_range: Option<bool>,
}

impl SignalType {
    /// The conversion ffmpeg applies for this declaration: an unspecified or unknown matrix is BT.601 and an
    /// unspecified range is limited (swscale's defaults).
    pub fn color_space(&self) -> ColorSpace {
        let matrix = match self.matrix_coefficients {
            Some(1) => Matrix::Bt709,
            Some(4) => Matrix::Fcc,
            Some(7) => Matrix::Smpte240m,
            Some(9) | Some(10) => Matrix::Bt2020,
            _ => Matrix::Bt601,
        };
        ColorSpace {
            matrix,
            full_range: self.full_range.unwrap_or(false),
        }
    }
}

/// The fields of a sequence parameter set that decide how (and whether) it is decoded in-process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sps {
    pub profile_idc: u8,
    /// 0 monochrome (4:0:0), 1 4:2:0, 2 4:2:2, 3 4:4:4 (1 where the profile has no such field).
    pub chroma_format_idc: u32,
    pub bit_depth_luma: u32,
    pub bit_depth_chroma: u32,
    /// False for field (interlaced, PAFF/MBAFF) coding.
    pub frame_mbs_only: bool,
    pub signal: SignalType,
}

impl Sps {
    /// The profile's name as ffmpeg prints it (for messages).
    pub fn profile_name(&self) -> String {
        match self.profile_idc {
            66 => "Baseline".into(),
            77 => "Main".into(),
            88 => "Extended".into(),
            100 => "High".into(),
            110 => "High 10".into(),
            122 => "High 4:2:2".into(),
            244 => "High 4:4:4 Predictive".into(),
            44 => "CAVLC 4:4:4 Intra".into(),
            other => format!("profile_idc {other}"),
        }
    }

    /// Why OpenH264 cannot decode this stream (it decodes 8-bit 4:2:0 and 4:0:0 progressive pictures only, and
    /// fails on the rest with a bare error code), or `None` when it can.
    pub fn not_in_process(&self) -> Option<String> {
        let mut why = Vec::new();
        if self.bit_depth_luma != 8 || self.bit_depth_chroma != 8 {
            why.push(format!(
                "{}-bit samples",
                self.bit_depth_luma.max(self.bit_depth_chroma)
            ));
        }
        match self.chroma_format_idc {
            0 | 1 => {}
            2 => why.push("4:2:2 chroma".into()),
            3 => why.push("4:4:4 chroma".into()),
            other => why.push(format!("chroma_format_idc {other}")),
        }
        if !self.frame_mbs_only {
            why.push("interlaced (field-coded) pictures".into());
        }
        (!why.is_empty())
            .then(|| format!("H.264 {} with {}", self.profile_name(), why.join(" and ")))
    }

    /// Monochrome (4:0:0): the decoder's chroma planes hold nothing and must not be read.
    pub fn is_monochrome(&self) -> bool {
        self.chroma_format_idc == 0
    }
}

/// Parse a sequence parameter set NAL unit (header byte included) up to the VUI's video signal type. `None` when
/// the unit is not an SPS or is cut short.
pub fn parse_sps(nal: &[u8]) -> Option<Sps> {
    if nal.first()? & 0x1f != 7 {
        return None;
    }
    let rbsp = unescape_rbsp(&nal[1..]);
    let mut r = BitReader::new(&rbsp);
    let profile_idc = r.bits(8)?;
    r.bits(16)?; // constraint flags, level_idc
    r.ue()?; // seq_parameter_set_id
    let mut sps = Sps {
        profile_idc: profile_idc as u8,
        chroma_format_idc: 1,
        bit_depth_luma: 8,
        bit_depth_chroma: 8,
        frame_mbs_only: true,
        signal: SignalType::default(),
    };
    if matches!(
        profile_idc,
        100 | 110 | 122 | 244 | 44 | 83 | 86 | 118 | 128 | 138 | 139 | 134 | 135
    ) {
        let chroma_format_idc = r.ue()?;
        sps.chroma_format_idc = chroma_format_idc;
        if chroma_format_idc == 3 {
            r.bit()?; // separate_colour_plane_flag
        }
        sps.bit_depth_luma = 8 + r.ue()?;
        sps.bit_depth_chroma = 8 + r.ue()?;
        r.bit()?; // qpprime_y_zero_transform_bypass_flag
        if r.bit()? == 1 {
            let lists = if chroma_format_idc != 3 { 8 } else { 12 };
            for i in 0..lists {
                if r.bit()? == 1 {
                    skip_scaling_list(&mut r, if i < 6 { 16 } else { 64 })?;
                }
            }
        }
    }
    r.ue()?; // log2_max_frame_num_minus4
    match r.ue()? {
        0 => {
            r.ue()?; // log2_max_pic_order_cnt_lsb_minus4
        }
        1 => {
            r.bit()?; // delta_pic_order_always_zero_flag
            r.se()?; // offset_for_non_ref_pic
            r.se()?; // offset_for_top_to_bottom_field
            for _ in 0..r.ue()? {
                r.se()?;
            }
        }
        _ => {}
    }
    r.ue()?; // max_num_ref_frames
    r.bit()?; // gaps_in_frame_num_value_allowed_flag
    r.ue()?; // pic_width_in_mbs_minus1
    r.ue()?; // pic_height_in_map_units_minus1
    sps.frame_mbs_only = r.bit()? == 1;
    if !sps.frame_mbs_only {
        r.bit()?; // mb_adaptive_frame_field_flag
    }
    r.bit()?; // direct_8x8_inference_flag
    if r.bit()? == 1 {
        for _ in 0..4 {
            r.ue()?; // frame_crop_{left,right,top,bottom}_offset
        }
    }
    let signal = &mut sps.signal;
    if r.bit()? == 0 {
        return Some(sps); // no VUI
    }
    if r.bit()? == 1 && r.bits(8)? == 255 {
        r.bits(32)?; // sar_width, sar_height
    }
    if r.bit()? == 1 {
        r.bit()?; // overscan_appropriate_flag
    }
    if r.bit()? == 1 {
        r.bits(3)?; // video_format
        signal.full_range = Some(r.bit()? == 1);
        if r.bit()? == 1 {
            r.bits(16)?; // colour_primaries, transfer_characteristics
            signal.matrix_coefficients = Some(r.bits(8)? as u8);
        }
    }
    Some(sps)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes bits and Exp-Golomb codes, to build SPS units for the tests.
    #[derive(Default)]
    struct BitWriter {
        bytes: Vec<u8>,
        n: usize,
    }

    impl BitWriter {
        fn bit(&mut self, b: u32) {
            if self.n.is_multiple_of(8) {
                self.bytes.push(0);
            }
            if b != 0 {
                *self.bytes.last_mut().unwrap() |= 1 << (7 - self.n % 8);
            }
            self.n += 1;
        }
        fn bits(&mut self, v: u32, n: u32) {
            for i in (0..n).rev() {
                self.bit((v >> i) & 1);
            }
        }
        fn ue(&mut self, v: u32) {
            let x = v + 1;
            let len = 32 - x.leading_zeros();
            self.bits(0, len - 1);
            self.bits(x, len);
        }
        fn se(&mut self, v: i32) {
            self.ue(if v > 0 {
                2 * v as u32 - 1
            } else {
                (-2 * v) as u32
            });
        }
    }

    fn high_sps(vui: impl Fn(&mut BitWriter), scaling: bool, poc_type: u32) -> Vec<u8> {
        let mut w = BitWriter::default();
        w.bits(100, 8); // High
        w.bits(0, 8);
        w.bits(31, 8);
        w.ue(0);
        w.ue(1); // 4:2:0
        w.ue(0);
        w.ue(0);
        w.bit(0);
        w.bit(scaling as u32);
        if scaling {
            for _ in 0..8 {
                w.bit(1);
                // Two deltas: 8 → 11, then 11 → 0, which ends the list whatever its size.
                w.se(3);
                w.se(-11);
            }
        }
        w.ue(0);
        w.ue(poc_type);
        if poc_type == 0 {
            w.ue(2);
        } else if poc_type == 1 {
            w.bit(0);
            w.se(-2);
            w.se(0);
            w.ue(2);
            w.se(1);
            w.se(-1);
        }
        w.ue(4);
        w.bit(0);
        w.ue(19); // 320 px
        w.ue(11); // 192 px
        w.bit(1);
        w.bit(1);
        w.bit(1); // cropping to 180 rows
        w.ue(0);
        w.ue(0);
        w.ue(0);
        w.ue(6);
        vui(&mut w);
        w.bit(1); // rbsp stop bit
        let mut nal = vec![0x67];
        // Escape as an encoder would.
        let mut zeros = 0;
        for b in w.bytes {
            if zeros >= 2 && b <= 3 {
                nal.push(3);
                zeros = 0;
            }
            zeros = if b == 0 { zeros + 1 } else { 0 };
            nal.push(b);
        }
        nal
    }

    #[test]
    fn reads_matrix_and_range_from_the_vui() {
        let vui = |w: &mut BitWriter| {
            w.bit(1); // vui present
            w.bit(1); // aspect ratio info
            w.bits(255, 8);
            w.bits(4, 16);
            w.bits(3, 16);
            w.bit(0); // overscan
            w.bit(1); // video signal type
            w.bits(5, 3);
            w.bit(1); // full range
            w.bit(1); // colour description
            w.bits(1, 8);
            w.bits(1, 8);
            w.bits(1, 8); // BT.709
        };
        for (scaling, poc) in [(false, 0), (true, 1), (true, 2)] {
            let sps = parse_sps(&high_sps(vui, scaling, poc)).unwrap();
            assert_eq!(
                (
                    sps.chroma_format_idc,
                    sps.bit_depth_luma,
                    sps.frame_mbs_only
                ),
                (1, 8, true)
            );
            assert_eq!(sps.not_in_process(), None);
            let s = sps.signal;
            assert_eq!(
                s.matrix_coefficients,
                Some(1),
                "scaling {scaling} poc {poc}"
            );
            assert_eq!(s.full_range, Some(true));
            assert_eq!(
                s.color_space(),
                ColorSpace {
                    matrix: Matrix::Bt709,
                    full_range: true
                }
            );
        }
    }

    #[test]
    fn defaults_to_bt601_limited_without_a_description() {
        let none = |w: &mut BitWriter| w.bit(0);
        let s = parse_sps(&high_sps(none, false, 0)).unwrap().signal;
        assert_eq!(s, SignalType::default());
        assert_eq!(
            s.color_space(),
            ColorSpace {
                matrix: Matrix::Bt601,
                full_range: false
            }
        );
        // Range given, matrix not.
        let range_only = |w: &mut BitWriter| {
            w.bit(1);
            w.bit(0);
            w.bit(0);
            w.bit(1);
            w.bits(5, 3);
            w.bit(0);
            w.bit(0);
        };
        let s = parse_sps(&high_sps(range_only, false, 0)).unwrap().signal;
        assert_eq!(s.full_range, Some(false));
        assert_eq!(s.matrix_coefficients, None);
    }

    #[test]
    fn rejects_non_sps_and_truncated_units() {
        assert_eq!(parse_sps(&[0x68, 0xee, 0x3c, 0x80]), None);
        assert_eq!(parse_sps(&[]), None);
        let full = high_sps(|w| w.bit(0), false, 0);
        assert_eq!(parse_sps(&full[..4]), None);
    }

    #[test]
    fn removes_emulation_prevention_bytes() {
        assert_eq!(
            unescape_rbsp(&[0, 0, 3, 1, 0, 0, 3, 0, 5]),
            vec![0, 0, 1, 0, 0, 0, 5]
        );
    }
}
