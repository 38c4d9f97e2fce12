//! Plan codecs that carry a SAPA function as its name plus its [`FunctionKey`] blob.
//!
//! They wrap Ballista's own codecs (its plan nodes, table providers and the file formats that
//! COPY needs) and add the user-defined functions and the positioned input of `sapa_poison`
//! ([`super::positioned`]): encoding writes the key of a SAPA
//! function (other functions keep travelling by name), decoding rebuilds the function from this
//! process's [`Catalog`].

use std::sync::Arc;

use arrow::datatypes::SchemaRef;
use ballista_core::serde::{BallistaLogicalExtensionCodec, BallistaPhysicalExtensionCodec};
use datafusion::catalog::TableProvider;
use datafusion::common::{Result as DfResult, TableReference, not_impl_err};
use datafusion::datasource::file_format::FileFormatFactory;
use datafusion::execution::TaskContext;
use datafusion::logical_expr::{Extension, LogicalPlan, ScalarUDF, WindowUDF};
use datafusion::physical_plan::ExecutionPlan;
use datafusion_proto::logical_plan::LogicalExtensionCodec;
use datafusion_proto::physical_plan::{PhysicalExtensionCodec, PhysicalProtoConverterExtension};

use super::Catalog;
use super::positioned::{PositionedParquet, PositionedScan};
use crate::sql::{key_of_udf, key_of_udwf};

fn encode_udf(node: &ScalarUDF, buf: &mut Vec<u8>) -> DfResult<()> {
    if let Some(key) = key_of_udf(node) {
        buf.extend_from_slice(&key.to_blob());
    }
    Ok(())
}

fn encode_udwf(node: &WindowUDF, buf: &mut Vec<u8>) -> DfResult<()> {
    if let Some(key) = key_of_udwf(node) {
        buf.extend_from_slice(&key.to_blob());
    }
    Ok(())
}

fn decode_udf(catalog: &Catalog, name: &str, buf: &[u8]) -> DfResult<Arc<ScalarUDF>> {
    if buf.is_empty() && !name.starts_with("sapa_") {
        // Keeps DataFusion's own "no such function" error for everything else.
        return not_impl_err!("no scalar function named {name}");
    }
    catalog.resolve_udf(name, buf)
}

fn decode_udwf(catalog: &Catalog, name: &str, buf: &[u8]) -> DfResult<Arc<WindowUDF>> {
    if buf.is_empty() && !name.starts_with("sapa_") {
        return not_impl_err!("no window function named {name}");
    }
    catalog.resolve_udwf(name, buf)
}

#[derive(Debug)]
pub struct SapaLogicalCodec {
    inner: BallistaLogicalExtensionCodec,
    catalog: Arc<Catalog>,
}

impl SapaLogicalCodec {
    pub fn new(catalog: Arc<Catalog>) -> Self {
        SapaLogicalCodec { inner: BallistaLogicalExtensionCodec::default(), catalog }
    }
}

impl LogicalExtensionCodec for SapaLogicalCodec {
    fn try_decode(
        &self,
        buf: &[u8],
        inputs: &[LogicalPlan],
        ctx: &TaskContext,
    ) -> DfResult<Extension> {
        self.inner.try_decode(buf, inputs, ctx)
    }

    fn try_encode(&self, node: &Extension, buf: &mut Vec<u8>) -> DfResult<()> {
        self.inner.try_encode(node, buf)
    }

    fn try_decode_table_provider(
        &self,
        buf: &[u8],
        table_ref: &TableReference,
        schema: SchemaRef,
        ctx: &TaskContext,
    ) -> DfResult<Arc<dyn TableProvider>> {
        match PositionedParquet::decode(buf) {
            Some(table) => Ok(Arc::new(table?)),
            None => self.inner.try_decode_table_provider(buf, table_ref, schema, ctx),
        }
    }

    fn try_encode_table_provider(
        &self,
        table_ref: &TableReference,
        node: Arc<dyn TableProvider>,
        buf: &mut Vec<u8>,
    ) -> DfResult<()> {
        if let Some(table) = node.downcast_ref::<PositionedParquet>() {
            buf.extend(table.encode());
            return Ok(());
        }
        self.inner.try_encode_table_provider(table_ref, node, buf)
    }

    fn try_decode_file_format(
        &self,
        buf: &[u8],
        ctx: &TaskContext,
    ) -> DfResult<Arc<dyn FileFormatFactory>> {
        self.inner.try_decode_file_format(buf, ctx)
    }

    fn try_encode_file_format(
        &self,
        buf: &mut Vec<u8>,
        node: Arc<dyn FileFormatFactory>,
    ) -> DfResult<()> {
        self.inner.try_encode_file_format(buf, node)
    }

    fn try_decode_udf(&self, name: &str, buf: &[u8]) -> DfResult<Arc<ScalarUDF>> {
        decode_udf(&self.catalog, name, buf)
    }

    fn try_encode_udf(&self, node: &ScalarUDF, buf: &mut Vec<u8>) -> DfResult<()> {
        encode_udf(node, buf)
    }

    fn try_decode_udwf(&self, name: &str, buf: &[u8]) -> DfResult<Arc<WindowUDF>> {
        decode_udwf(&self.catalog, name, buf)
    }

    fn try_encode_udwf(&self, node: &WindowUDF, buf: &mut Vec<u8>) -> DfResult<()> {
        encode_udwf(node, buf)
    }
}

#[derive(Debug)]
pub struct SapaPhysicalCodec {
    inner: BallistaPhysicalExtensionCodec,
    catalog: Arc<Catalog>,
}

impl SapaPhysicalCodec {
    pub fn new(catalog: Arc<Catalog>) -> Self {
        SapaPhysicalCodec { inner: BallistaPhysicalExtensionCodec::default(), catalog }
    }
}

impl PhysicalExtensionCodec for SapaPhysicalCodec {
    fn try_decode(
        &self,
        buf: &[u8],
        inputs: &[Arc<dyn ExecutionPlan>],
        ctx: &TaskContext,
        proto_converter: &dyn PhysicalProtoConverterExtension,
    ) -> DfResult<Arc<dyn ExecutionPlan>> {
        match PositionedScan::decode(buf) {
            Some(scan) => Ok(Arc::new(scan?)),
            None => self.inner.try_decode(buf, inputs, ctx, proto_converter),
        }
    }

    fn try_encode(
        &self,
        node: Arc<dyn ExecutionPlan>,
        buf: &mut Vec<u8>,
        proto_converter: &dyn PhysicalProtoConverterExtension,
    ) -> DfResult<()> {
        if let Some(scan) = node.downcast_ref::<PositionedScan>() {
            buf.extend(scan.encode());
            return Ok(());
        }
        self.inner.try_encode(node, buf, proto_converter)
    }

    fn try_decode_udf(&self, name: &str, buf: &[u8]) -> DfResult<Arc<ScalarUDF>> {
        decode_udf(&self.catalog, name, buf)
    }

    fn try_encode_udf(&self, node: &ScalarUDF, buf: &mut Vec<u8>) -> DfResult<()> {
        encode_udf(node, buf)
    }

    fn try_decode_udwf(&self, name: &str, buf: &[u8]) -> DfResult<Arc<WindowUDF>> {
        decode_udwf(&self.catalog, name, buf)
    }

    fn try_encode_udwf(&self, node: &WindowUDF, buf: &mut Vec<u8>) -> DfResult<()> {
        encode_udwf(node, buf)
    }
}
