//! Reads `openapi.yaml` and checks JSON values against its schemas with the `jsonschema` crate
//! (JSON Schema 2020-12, the dialect of OpenAPI 3.1). The whole document is one registry resource,
//! so a schema's `$ref`s resolve inside it as they do for any OpenAPI tool.

use jsonschema::{Keyword, Registry, ValidationError, Validator, paths::Location};
use serde_json::{Map, Value, json};

/// The document's base URI in the registry.
const BASE: &str = "urn:panoloc:openapi";

/// Keywords a schema in the document may use: JSON Schema 2020-12's plus OpenAPI's own. A typo
/// (`requried`) would be ignored by any validator, so the document is checked against this list.
const KEYWORDS: &[&str] = &[
    "$ref",
    "$defs",
    "$id",
    "$schema",
    "$comment",
    "$anchor",
    "type",
    "enum",
    "const",
    "properties",
    "required",
    "dependentRequired",
    "additionalProperties",
    "patternProperties",
    "propertyNames",
    "items",
    "prefixItems",
    "contains",
    "minItems",
    "maxItems",
    "uniqueItems",
    "minProperties",
    "maxProperties",
    "minimum",
    "maximum",
    "exclusiveMinimum",
    "exclusiveMaximum",
    "multipleOf",
    "minLength",
    "maxLength",
    "pattern",
    "format",
    "allOf",
    "anyOf",
    "oneOf",
    "not",
    "if",
    "then",
    "else",
    "title",
    "description",
    "default",
    "examples",
    "deprecated",
    "readOnly",
    "writeOnly",
    "contentMediaType",
    "contentEncoding",
    "example",
    "discriminator",
    "xml",
    "externalDocs",
];

pub struct Spec {
    doc: Value,
    registry: Registry<'static>,
}

impl Spec {
    pub fn load() -> Self {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi.yaml");
        let yaml: serde_yaml::Value = serde_yaml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let doc = serde_json::to_value(yaml).unwrap();
        check_keywords(&doc);
        let registry = Registry::new()
            .add(BASE, jsonschema::Draft::Draft202012.create_resource(doc.clone()))
            .and_then(|r| r.prepare())
            .unwrap_or_else(|e| panic!("openapi.yaml as a JSON Schema resource: {e}"));
        Self { doc, registry }
    }

    /// (method, path) of every documented operation.
    pub fn operations(&self) -> Vec<(String, String)> {
        let mut out = Vec::new();
        for (path, item) in self.doc["paths"].as_object().unwrap() {
            for method in item.as_object().unwrap().keys() {
                out.push((method.clone(), path.clone()));
            }
        }
        out
    }

    /// A validator for the schema at `pointer` (a JSON pointer into the document, `$ref`s allowed
    /// along the way, e.g. `/components/schemas/Job`).
    pub fn validator(&self, pointer: &str) -> Validator {
        let target = self.doc.pointer(pointer).unwrap_or_else(|| panic!("no schema at {pointer}"));
        assert!(target.is_object(), "{pointer} is not a schema");
        jsonschema::options()
            .with_draft(jsonschema::Draft::Draft202012)
            .with_registry(&self.registry)
            .with_keyword("type", strict_type)
            .build(&json!({ "$ref": format!("{BASE}#{}", fragment(pointer)) }))
            .unwrap_or_else(|e| panic!("compiling {pointer}: {e}"))
    }

    /// The pointer to the JSON schema of one documented response, through a response `$ref`.
    fn response_schema(&self, path: &str, method: &str, status: u16) -> String {
        let responses = &self.doc["paths"][path][method]["responses"];
        assert!(responses.is_object(), "{method} {path} is not documented");
        let mut pointer = format!("/paths/{}/{method}/responses/{status}", escape(path));
        let response = &responses[status.to_string()];
        assert!(!response.is_null(), "{method} {path} does not document status {status}");
        if let Some(r) = response.get("$ref").and_then(Value::as_str) {
            pointer = r.strip_prefix('#').unwrap_or_else(|| panic!("a $ref outside the document: {r}")).to_owned();
        }
        pointer + "/content/application~1json/schema"
    }

    /// Checks `value` against the schema at `pointer`; the error lists every violation.
    pub fn check(&self, pointer: &str, value: &Value) -> Result<(), String> {
        let validator = self.validator(pointer);
        let errors: Vec<String> = validator.iter_errors(value).map(|e| format!("{}: {e}", e.instance_path())).collect();
        if errors.is_empty() { Ok(()) } else { Err(errors.join("; ")) }
    }

    /// Checks a served JSON body against the documented schema for that status.
    pub fn validate_response(&self, path: &str, method: &str, status: u16, body: &Value) {
        if let Err(e) = self.check_response(path, method, status, body) {
            panic!("{method} {path} {status}: {e}\nbody: {body}");
        }
    }

    /// [`Spec::validate_response`] as a result.
    pub fn check_response(&self, path: &str, method: &str, status: u16, body: &Value) -> Result<(), String> {
        self.check(&self.response_schema(path, method, status), body)
    }

    /// Validates every JSON example in the responses; returns how many there were.
    pub fn validate_examples(&self) -> usize {
        let mut checked = 0;
        for (path, item) in self.doc["paths"].as_object().unwrap() {
            for (method, op) in item.as_object().unwrap() {
                for status in op["responses"].as_object().unwrap().keys() {
                    let status: u16 = status.parse().unwrap();
                    let schema = self.response_schema(path, method, status);
                    let media = schema.strip_suffix("/schema").unwrap();
                    if let Some(example) = self.doc.pointer(&format!("{media}/example")) {
                        if let Err(e) = self.check(&schema, example) {
                            panic!("example of {method} {path} {status}: {e}");
                        }
                        checked += 1;
                    }
                }
            }
        }
        checked
    }
}

/// A JSON pointer as a URI fragment: `{id}` in a path is not a valid fragment character.
fn fragment(pointer: &str) -> String {
    let mut out = String::new();
    for b in pointer.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~!$&'()*+,;=:@/".contains(&b) {
            out.push(char::from(b));
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

/// A JSON pointer segment (RFC 6901).
fn escape(segment: &str) -> String {
    segment.replace('~', "~0").replace('/', "~1")
}

/// Panics on a keyword outside [`KEYWORDS`] in any schema of the document.
fn check_keywords(doc: &Value) {
    fn schema(v: &Value, at: &str) {
        let Some(obj) = v.as_object() else { return };
        for (key, sub) in obj {
            assert!(KEYWORDS.contains(&key.as_str()), "openapi.yaml {at}: unknown schema keyword {key:?}");
            match key.as_str() {
                "properties" | "patternProperties" | "$defs" => {
                    for (name, s) in sub.as_object().into_iter().flatten() {
                        schema(s, &format!("{at}/{key}/{name}"));
                    }
                }
                "allOf" | "anyOf" | "oneOf" | "prefixItems" => {
                    for (i, s) in sub.as_array().into_iter().flatten().enumerate() {
                        schema(s, &format!("{at}/{key}/{i}"));
                    }
                }
                "items" | "additionalProperties" | "not" | "if" | "then" | "else" | "contains" | "propertyNames" => {
                    schema(sub, &format!("{at}/{key}"))
                }
                _ => {}
            }
        }
    }
    // Every `schema` of a parameter, header or media type, and every component schema.
    fn walk(v: &Value, at: &str) {
        match v {
            Value::Object(obj) => {
                for (key, sub) in obj {
                    let here = format!("{at}/{key}");
                    if key == "schema" {
                        schema(sub, &here);
                    } else if at == "/components" && key == "schemas" {
                        for (name, s) in sub.as_object().unwrap() {
                            schema(s, &format!("{here}/{name}"));
                        }
                    } else {
                        walk(sub, &here);
                    }
                }
            }
            Value::Array(a) => a.iter().enumerate().for_each(|(i, sub)| walk(sub, &format!("{at}/{i}"))),
            _ => {}
        }
    }
    walk(doc, "");
}

/// `type` as JSON Schema defines it, except that `integer` takes only numbers written without a
/// fraction or exponent: a server that sends `512.0` for a pixel count breaks typed clients, and the
/// standard keyword (any number with a zero fraction) would let it pass.
fn strict_type<'a>(
    _parent: &'a Map<String, Value>,
    value: &'a Value,
    _location: Location,
) -> Result<Box<dyn for<'i> Keyword<'i>>, ValidationError<'a>> {
    let types: Vec<String> = match value {
        Value::String(s) => vec![s.clone()],
        Value::Array(a) => a.iter().filter_map(Value::as_str).map(str::to_owned).collect(),
        _ => return Err(ValidationError::custom("`type` is neither a string nor an array")),
    };
    for t in &types {
        if !["null", "boolean", "object", "array", "number", "integer", "string"].contains(&t.as_str()) {
            return Err(ValidationError::custom(format!("unknown type {t:?}")));
        }
    }
    Ok(Box::new(StrictType(types)))
}

struct StrictType(Vec<String>);

impl<'i> Keyword<'i> for StrictType {
    fn validate(&self, instance: &'i Value) -> Result<(), ValidationError<'i>> {
        if self.is_valid(instance) {
            Ok(())
        } else {
            Err(ValidationError::custom(format!("{instance} is not of type {:?}", self.0)))
        }
    }

    fn is_valid(&self, instance: &'i Value) -> bool {
        self.0.iter().any(|t| match t.as_str() {
            "null" => instance.is_null(),
            "boolean" => instance.is_boolean(),
            "object" => instance.is_object(),
            "array" => instance.is_array(),
            "number" => instance.is_number(),
            "integer" => instance.is_i64() || instance.is_u64(),
            "string" => instance.is_string(),
            _ => false,
        })
    }
}
