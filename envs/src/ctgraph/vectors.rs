use serde_json::Value;

use crate::vectors::ReplayReport;

pub fn replay(_file: &Value) -> Result<ReplayReport, String> {
    Err("this family is being ported".to_owned())
}
