//! A small ONNX graph builder: named inputs and outputs, initializers (weights embedded as
//! `raw_data`), nodes with generated value names, and the few composite layers the exported
//! networks share (linear layers, spiral convolutions, the hierarchy's resampling).

use super::proto::{
    AttributeProto, GraphProto, NodeProto, TensorProto, TensorShapeProto, TypeProto,
    ValueInfoProto, attribute_type, tensor_shape_proto, type_proto,
};
use super::proto::{DATA_TYPE_FLOAT, DATA_TYPE_INT64};
use std::collections::BTreeSet;

/// One dimension of a graph input or output: fixed, or named (dynamic, e.g. the batch).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dim {
    Fixed(usize),
    Named(&'static str),
}

/// An element type of a graph input or output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Elem {
    F32,
    I64,
}

impl Elem {
    fn code(self) -> i32 {
        match self {
            Elem::F32 => DATA_TYPE_FLOAT,
            Elem::I64 => DATA_TYPE_INT64,
        }
    }
}

/// A node attribute.
#[derive(Debug, Clone, PartialEq)]
pub enum Attr {
    Int(&'static str, i64),
    Float(&'static str, f32),
    Ints(&'static str, Vec<i64>),
}

impl Attr {
    fn proto(&self) -> AttributeProto {
        let base = |name: &str, r#type| AttributeProto {
            name: name.to_string(),
            r#type,
            ..AttributeProto::default()
        };
        match self {
            Attr::Int(name, i) => AttributeProto {
                i: *i,
                ..base(name, attribute_type::INT)
            },
            Attr::Float(name, f) => AttributeProto {
                f: *f,
                ..base(name, attribute_type::FLOAT)
            },
            Attr::Ints(name, ints) => AttributeProto {
                ints: ints.clone(),
                ..base(name, attribute_type::INTS)
            },
        }
    }
}

/// Builds one `GraphProto`.
#[derive(Debug, Default)]
pub struct GraphBuilder {
    name: String,
    nodes: Vec<NodeProto>,
    initializers: Vec<TensorProto>,
    inputs: Vec<ValueInfoProto>,
    outputs: Vec<ValueInfoProto>,
    names: BTreeSet<String>,
    counter: usize,
}

fn value_info(name: &str, elem: Elem, dims: &[Dim], doc: &str) -> ValueInfoProto {
    let dim = dims
        .iter()
        .map(|d| tensor_shape_proto::Dimension {
            value: Some(match d {
                Dim::Fixed(n) => tensor_shape_proto::dimension::Value::DimValue(*n as i64),
                Dim::Named(s) => tensor_shape_proto::dimension::Value::DimParam(s.to_string()),
            }),
        })
        .collect();
    ValueInfoProto {
        name: name.to_string(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(type_proto::Tensor {
                elem_type: elem.code(),
                shape: Some(TensorShapeProto { dim }),
            })),
        }),
        doc_string: doc.to_string(),
    }
}

impl GraphBuilder {
    pub fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            ..Self::default()
        }
    }

    /// The finished graph.
    pub fn finish(self, doc: &str) -> GraphProto {
        GraphProto {
            node: self.nodes,
            name: self.name,
            initializer: self.initializers,
            doc_string: doc.to_string(),
            input: self.inputs,
            output: self.outputs,
        }
    }

    /// Declares a graph input; returns its name.
    pub fn input(&mut self, name: &str, elem: Elem, dims: &[Dim], doc: &str) -> String {
        self.names.insert(name.to_string());
        self.inputs.push(value_info(name, elem, dims, doc));
        name.to_string()
    }

    /// Declares `value` as the graph output `name` (through an `Identity` when they differ).
    pub fn output(&mut self, value: &str, name: &str, elem: Elem, dims: &[Dim], doc: &str) {
        if value != name {
            self.node("Identity", &[value], &[name], &[]);
        }
        self.outputs.push(value_info(name, elem, dims, doc));
    }

    /// `value` under the fixed name `name` (an `Identity`), so that a checker can make it an
    /// output; returns `name`.
    pub fn name_value(&mut self, value: &str, name: &str) -> String {
        self.names.insert(name.to_string());
        self.node("Identity", &[value], &[name], &[]);
        name.to_string()
    }

    /// A fresh value name starting with `hint`.
    fn fresh(&mut self, hint: &str) -> String {
        loop {
            self.counter += 1;
            let name = format!("{hint}:{}", self.counter);
            if self.names.insert(name.clone()) {
                return name;
            }
        }
    }

    fn node(&mut self, op: &str, inputs: &[&str], outputs: &[&str], attrs: &[Attr]) {
        let index = self.nodes.len();
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|s| s.to_string()).collect(),
            name: format!("{op}_{index}"),
            op_type: op.to_string(),
            attribute: attrs.iter().map(Attr::proto).collect(),
            domain: String::new(),
        });
    }

    /// A node with one output; returns the output's name.
    pub fn op(&mut self, op: &str, inputs: &[&str], attrs: &[Attr]) -> String {
        let out = self.fresh(op);
        self.node(op, inputs, &[&out], attrs);
        out
    }

    /// A node with `n` outputs.
    pub fn op_n(&mut self, op: &str, inputs: &[&str], n: usize, attrs: &[Attr]) -> Vec<String> {
        let outs: Vec<String> = (0..n).map(|_| self.fresh(op)).collect();
        let refs: Vec<&str> = outs.iter().map(String::as_str).collect();
        self.node(op, inputs, &refs, attrs);
        outs
    }

    /// An f32 initializer named `name` (reused if it exists already).
    pub fn f32s(&mut self, name: &str, dims: &[usize], data: &[f32]) -> String {
        let bytes = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.initializer(name, DATA_TYPE_FLOAT, dims, bytes)
    }

    /// An i64 initializer named `name` (reused if it exists already).
    pub fn i64s(&mut self, name: &str, dims: &[usize], data: &[i64]) -> String {
        let bytes = data.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.initializer(name, DATA_TYPE_INT64, dims, bytes)
    }

    /// A scalar f32 constant.
    pub fn scalar(&mut self, name: &str, value: f32) -> String {
        self.f32s(name, &[], &[value])
    }

    fn initializer(&mut self, name: &str, data_type: i32, dims: &[usize], raw: Vec<u8>) -> String {
        if self.initializers.iter().any(|t| t.name == name) {
            return name.to_string();
        }
        self.names.insert(name.to_string());
        self.initializers.push(TensorProto {
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type,
            name: name.to_string(),
            raw_data: raw,
        });
        name.to_string()
    }

    /// `Reshape(x, shape)` (a 0 in `shape` copies that input dimension, -1 is inferred).
    pub fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let key = shape
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join("x");
        let s = self.i64s(&format!("shape[{key}]"), &[shape.len()], shape);
        self.op("Reshape", &[x, &s], &[])
    }

    /// `x @ w^T + b` for a weight `w` `[out, in]` (row-major) and an optional bias `[out]`.
    pub fn linear(
        &mut self,
        x: &str,
        name: &str,
        w: &[f32],
        out: usize,
        inp: usize,
        b: Option<&[f32]>,
    ) -> String {
        let wt = self.f32s(
            &format!("{name}.weight_t"),
            &[inp, out],
            &transpose(w, out, inp),
        );
        let y = self.op("MatMul", &[x, &wt], &[]);
        match b {
            Some(b) => {
                let bias = self.f32s(&format!("{name}.bias"), &[out], b);
                self.op("Add", &[&y, &bias], &[])
            }
            None => y,
        }
    }

    /// `x` `[B, V, C]` -> each vertex's spiral gathered and flattened, `[B, V, L*C]` (spiral
    /// position major, channel minor; id `V` is the padding, a zero row).
    pub fn spiral_gather(
        &mut self,
        x: &str,
        level: usize,
        spirals: &[u32],
        vertices: usize,
        len: usize,
        channels: usize,
    ) -> String {
        let pads = self.i64s("pads[+1 vertex]", &[6], &[0, 0, 0, 0, 1, 0]);
        let padded = self.op("Pad", &[x, &pads], &[]);
        let ids: Vec<i64> = spirals.iter().map(|&i| i64::from(i)).collect();
        let ids = self.i64s(&format!("level{level}.spirals"), &[vertices * len], &ids);
        let gathered = self.op("Gather", &[&padded, &ids], &[Attr::Int("axis", 1)]);
        self.reshape(&gathered, &[0, vertices as i64, (len * channels) as i64])
    }

    /// `x` `[B, V_coarse, C]` -> `[B, V_fine, C]`: fine vertex `i` = sum of `w[i][j] x[ids[i][j]]`.
    pub fn upsample(
        &mut self,
        x: &str,
        level: usize,
        ids: &[[u32; 3]],
        weights: &[[f32; 3]],
        coarse: usize,
    ) -> String {
        let fine = ids.len();
        // Zero-weight slots may name any vertex: point them at 0 so the gather stays in range.
        let flat_ids: Vec<i64> = ids
            .iter()
            .zip(weights)
            .flat_map(|(i, w)| {
                (0..3).map(move |j| {
                    if w[j] == 0.0 || i[j] as usize >= coarse {
                        0
                    } else {
                        i64::from(i[j])
                    }
                })
            })
            .collect();
        let flat_w: Vec<f32> = weights.iter().flatten().copied().collect();
        let ids = self.i64s(&format!("up{level}.ids"), &[fine * 3], &flat_ids);
        let w = self.f32s(&format!("up{level}.weights"), &[fine, 3, 1], &flat_w);
        let gathered = self.op("Gather", &[x, &ids], &[Attr::Int("axis", 1)]);
        let grouped = self.reshape(&gathered, &[0, fine as i64, 3, -1]);
        let weighted = self.op("Mul", &[&grouped, &w], &[]);
        let axes = self.i64s("axes[2]", &[1], &[2]);
        self.op(
            "ReduceSum",
            &[&weighted, &axes],
            &[Attr::Int("keepdims", 0)],
        )
    }

    /// `x` `[B, V_fine, C]` -> `[B, V_coarse, C]`: the kept vertices.
    pub fn downsample(&mut self, x: &str, level: usize, kept: &[u32]) -> String {
        let ids: Vec<i64> = kept.iter().map(|&i| i64::from(i)).collect();
        let ids = self.i64s(&format!("down{level}.ids"), &[kept.len()], &ids);
        self.op("Gather", &[x, &ids], &[Attr::Int("axis", 1)])
    }

    /// The op types used so far, each once.
    pub fn op_types(&self) -> BTreeSet<String> {
        self.nodes.iter().map(|n| n.op_type.clone()).collect()
    }
}

/// A row-major `[rows, cols]` matrix transposed to `[cols, rows]`.
pub fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = m[r * cols + c];
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn transpose_swaps_rows_and_columns() {
        // [[1, 2, 3], [4, 5, 6]] -> [[1, 4], [2, 5], [3, 6]]
        assert_eq!(
            transpose(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3),
            vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]
        );
    }

    #[test]
    fn initializers_are_shared_by_name_and_values_get_fresh_names() {
        let mut g = GraphBuilder::new("t");
        let x = g.input("x", Elem::F32, &[Dim::Named("B"), Dim::Fixed(2)], "");
        let a = g.reshape(&x, &[0, 2, 1]);
        let b = g.reshape(&a, &[0, 2, 1]);
        assert_ne!(a, b);
        let graph = g.finish("");
        assert_eq!(graph.initializer.len(), 1, "one shape constant, shared");
        assert_eq!(graph.node.len(), 2);
        assert_eq!(graph.node[1].input, vec![a, "shape[0x2x1]".to_string()]);
    }
}
