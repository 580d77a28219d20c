//! Segmentations: 3D Slicer `.seg.nrrd` (segment metadata, layered 4-D form), plain labelmap
//! NRRD and NIfTI, with segment selection by name or label value.

use std::path::{Path, PathBuf};

use crate::error::VolumeError;
use crate::volume::{nifti_io, nrrd, Geometry, LabelVolume, Mask};

/// One segment: where its voxels are (layer + label value) and how Slicer shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentInfo {
    pub id: String,
    pub name: String,
    pub label_value: u32,
    pub layer: usize,
    pub color: [f64; 3],
}

/// Which segment to take: by (case-insensitive) name or by label value.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(untagged)]
pub enum SegmentSelector {
    Label(u32),
    Name(String),
}

impl SegmentSelector {
    /// A string of digits selects a label value, anything else a name.
    pub fn parse(s: &str) -> Self {
        match s.trim().parse::<u32>() {
            Ok(v) => SegmentSelector::Label(v),
            Err(_) => SegmentSelector::Name(s.trim().to_string()),
        }
    }
}

impl std::fmt::Display for SegmentSelector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SegmentSelector::Label(v) => write!(f, "label {v}"),
            SegmentSelector::Name(n) => write!(f, "{n}"),
        }
    }
}

/// A loaded segmentation file.
#[derive(Debug, Clone)]
pub struct Segmentation {
    pub path: PathBuf,
    pub volume: LabelVolume,
    pub segments: Vec<SegmentInfo>,
}

fn is_seg_nrrd(p: &Path) -> bool {
    p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.to_lowercase().ends_with(".seg.nrrd"))
}

impl Segmentation {
    /// Load by extension: `.seg.nrrd`, `.nrrd`, `.nii`, `.nii.gz`.
    pub fn load(path: &Path) -> Result<Self, VolumeError> {
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("").to_lowercase();
        if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
            let (header, volume) = nrrd::read(path)?;
            Self::from_nrrd(path, header, volume)
        } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
            let volume = nifti_io::read(path)?;
            Ok(Self::from_labels(path, volume))
        } else {
            Err(VolumeError::UnknownFormat { path: path.to_path_buf() })
        }
    }

    /// Parse NRRD bytes already in memory (used by fuzzing and tests).
    pub fn from_nrrd_bytes(bytes: &[u8], path: &Path) -> Result<Self, VolumeError> {
        let (header, volume) = nrrd::parse(bytes, path)?;
        Self::from_nrrd(path, header, volume)
    }

    fn from_nrrd(path: &Path, header: nrrd::NrrdHeader, volume: LabelVolume) -> Result<Self, VolumeError> {
        let mut segments = Vec::new();
        for n in 0.. {
            let key = |f: &str| format!("Segment{n}_{f}");
            let Some(id) = header.key_value(&key("ID")) else { break };
            let name = header.key_value(&key("Name")).unwrap_or(id).to_string();
            let parse_u = |f: &str, default: usize| -> Result<usize, VolumeError> {
                match header.key_value(&key(f)) {
                    None => Ok(default),
                    Some(v) => v.trim().parse::<usize>().map_err(|_| VolumeError::Header {
                        path: path.to_path_buf(),
                        field: key(f),
                        msg: format!("'{v}' is not a non-negative integer"),
                    }),
                }
            };
            // Older layered files have one segment per layer with value 1 and no Layer key.
            let default_layer = if volume.layers.len() > 1 { n } else { 0 };
            let layer = parse_u("Layer", default_layer)?;
            let label_value = parse_u("LabelValue", 1)? as u32;
            if layer >= volume.layers.len() {
                return Err(VolumeError::Header {
                    path: path.to_path_buf(),
                    field: key("Layer"),
                    msg: format!("layer {layer} but the file has {} layer(s)", volume.layers.len()),
                });
            }
            let color = header
                .key_value(&key("Color"))
                .and_then(|c| {
                    let v: Vec<f64> = c.split_whitespace().filter_map(|x| x.parse().ok()).collect();
                    (v.len() == 3).then(|| [v[0], v[1], v[2]])
                })
                .unwrap_or([0.5, 0.5, 0.5]);
            segments.push(SegmentInfo { id: id.to_string(), name, label_value, layer, color });
            if n > 10_000 {
                break;
            }
        }
        if segments.is_empty() {
            if is_seg_nrrd(path) && volume.layers.len() > 1 {
                return Err(VolumeError::Header {
                    path: path.to_path_buf(),
                    field: "Segment0_ID".into(),
                    msg: "layered segmentation without segment metadata".into(),
                });
            }
            return Ok(Self::from_labels(path, volume));
        }
        Ok(Self { path: path.to_path_buf(), volume, segments })
    }

    /// A plain labelmap: one segment per distinct non-zero label, named "label N".
    pub fn from_labels(path: &Path, volume: LabelVolume) -> Self {
        let segments = volume.layers[0]
            .labels()
            .into_iter()
            .map(|v| SegmentInfo { id: format!("label_{v}"), name: format!("label {v}"), label_value: v, layer: 0, color: [0.5, 0.5, 0.5] })
            .collect();
        Self { path: path.to_path_buf(), volume, segments }
    }

    pub fn geometry(&self) -> &Geometry {
        &self.volume.geometry
    }

    /// Find a segment. Names match case-insensitively (exact, then unique prefix/substring);
    /// a label value matches the first segment with that value (plain labelmaps: that label).
    pub fn find(&self, sel: &SegmentSelector) -> Result<&SegmentInfo, VolumeError> {
        let found = match sel {
            SegmentSelector::Label(v) => self.segments.iter().find(|s| s.label_value == *v),
            SegmentSelector::Name(n) => {
                let lower = n.to_lowercase();
                self.segments.iter().find(|s| s.name.to_lowercase() == lower || s.id.to_lowercase() == lower).or_else(|| {
                    let partial: Vec<_> = self.segments.iter().filter(|s| s.name.to_lowercase().contains(&lower)).collect();
                    (partial.len() == 1).then(|| partial[0])
                })
            }
        };
        found.ok_or_else(|| VolumeError::MissingSegment {
            path: self.path.clone(),
            wanted: sel.to_string(),
            available: self
                .segments
                .iter()
                .map(|s| format!("'{}' (label {}, layer {})", s.name, s.label_value, s.layer))
                .collect::<Vec<_>>()
                .join(", "),
        })
    }

    /// Binary mask of a segment; an empty segment is an error.
    pub fn mask(&self, sel: &SegmentSelector) -> Result<Mask, VolumeError> {
        let s = self.find(sel)?;
        let data = self.volume.layers[s.layer].mask_of(s.label_value);
        let m = Mask { geometry: self.volume.geometry.clone(), data };
        if m.count() == 0 {
            return Err(VolumeError::EmptySegment { path: self.path.clone(), what: format!("segment '{}'", s.name), label: s.label_value });
        }
        Ok(m)
    }
}

/// A segment to write: its metadata and its mask (on the shared output geometry).
pub struct SegmentOut<'a> {
    pub name: &'a str,
    pub color: [f64; 3],
    pub mask: &'a [u8],
}

/// Write a 3D Slicer `.seg.nrrd`. Segments that overlap go to separate layers (Slicer's
/// layered 4-D form); non-overlapping segments share a layer with distinct label values.
pub fn write_seg_nrrd(path: &Path, geometry: &Geometry, segments: &[SegmentOut]) -> Result<(), crate::error::OutputError> {
    let n = geometry.len();
    let mut layers: Vec<Vec<u8>> = Vec::new();
    let mut kv: Vec<(String, String)> = Vec::new();
    for (si, s) in segments.iter().enumerate() {
        // First layer where this segment does not overlap any already placed voxel.
        let mut placed = None;
        for (li, layer) in layers.iter().enumerate() {
            if !s.mask.iter().zip(layer.iter()).any(|(&m, &l)| m != 0 && l != 0) {
                placed = Some(li);
                break;
            }
        }
        let li = placed.unwrap_or_else(|| {
            layers.push(vec![0u8; n]);
            layers.len() - 1
        });
        let label = layers[li].iter().copied().max().unwrap_or(0).saturating_add(1);
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for (v, &m) in s.mask.iter().enumerate() {
            if m != 0 {
                layers[li][v] = label;
                let c = geometry.unlinear(v);
                for a in 0..3 {
                    lo[a] = lo[a].min(c[a]);
                    hi[a] = hi[a].max(c[a]);
                }
            }
        }
        if lo[0] == usize::MAX {
            lo = [0; 3];
            hi = [0; 3];
        }
        let p = format!("Segment{si}_");
        kv.push((format!("{p}Color"), format!("{} {} {}", s.color[0], s.color[1], s.color[2])));
        kv.push((format!("{p}ColorAutoGenerated"), "0".into()));
        kv.push((format!("{p}Extent"), format!("{} {} {} {} {} {}", lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])));
        kv.push((format!("{p}ID"), format!("Segment_{}", si + 1)));
        kv.push((format!("{p}LabelValue"), label.to_string()));
        kv.push((format!("{p}Layer"), li.to_string()));
        kv.push((format!("{p}Name"), s.name.to_string()));
        kv.push((format!("{p}NameAutoGenerated"), "0".into()));
        kv.push((format!("{p}Tags"), "Segmentation.Status:completed|".into()));
    }
    if layers.is_empty() {
        layers.push(vec![0u8; n]);
    }
    kv.push(("Segmentation_ContainedRepresentationNames".into(), "Binary labelmap|".into()));
    kv.push(("Segmentation_MasterRepresentation".into(), "Binary labelmap".into()));
    kv.push(("Segmentation_ReferenceImageExtentOffset".into(), "0 0 0".into()));
    let refs: Vec<&[u8]> = layers.iter().map(|l| l.as_slice()).collect();
    let bytes = nrrd::to_bytes(geometry, &refs, &kv);
    nrrd::write(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Point3;

    #[test]
    fn seg_nrrd_round_trip_with_overlap_uses_layers() {
        let g = Geometry::axis_aligned([6, 5, 4], Point3::new(1.0, 2.0, 3.0), 0.4).unwrap();
        let n = g.len();
        let kidney: Vec<u8> = (0..n).map(|i| (i % 2) as u8).collect();
        let tumor: Vec<u8> = (0..n).map(|i| (i % 5 == 0) as u8).collect();
        let margin: Vec<u8> = (0..n).map(|i| (i % 5 == 1) as u8).collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.seg.nrrd");
        write_seg_nrrd(
            &path,
            &g,
            &[
                SegmentOut { name: "kidney", color: [0.8, 0.5, 0.4], mask: &kidney },
                SegmentOut { name: "tumor", color: [0.9, 0.1, 0.1], mask: &tumor },
                SegmentOut { name: "margin", color: [0.1, 0.8, 0.1], mask: &margin },
            ],
        )
        .unwrap();
        let s = Segmentation::load(&path).unwrap();
        assert_eq!(s.segments.len(), 3);
        assert!(s.volume.layers.len() >= 2, "overlapping segments need two layers");
        assert_eq!(s.geometry(), &g);
        for (name, m) in [("kidney", &kidney), ("tumor", &tumor), ("margin", &margin)] {
            let got = s.mask(&SegmentSelector::Name(name.into())).unwrap();
            assert_eq!(&got.data, m, "segment {name}");
        }
        let e = s.mask(&SegmentSelector::Name("liver".into())).unwrap_err().to_string();
        assert!(e.contains("liver") && e.contains("kidney") && e.contains("x.seg.nrrd"), "{e}");
    }

    #[test]
    fn selector_parsing() {
        assert_eq!(SegmentSelector::parse("2"), SegmentSelector::Label(2));
        assert_eq!(SegmentSelector::parse("right kidney"), SegmentSelector::Name("right kidney".into()));
    }
}
