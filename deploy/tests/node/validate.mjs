// Validates Prometheus Operator resources (JSON on stdin, one object) against the
// operator's CRD schemas, as packaged by kubernetes-models. Exit 0 when valid, 1 with
// the validator's message when not.
import * as v1 from "@kubernetes-models/prometheus-operator/monitoring.coreos.com/v1";

let input = "";
for await (const chunk of process.stdin) input += chunk;
const object = JSON.parse(input);
const Kind = v1[object.kind];
if (object.apiVersion !== "monitoring.coreos.com/v1" || !Kind) {
  console.error(`not a monitoring.coreos.com/v1 kind this validator knows: ${object.apiVersion} ${object.kind}`);
  process.exit(1);
}
try {
  new Kind(object).validate();
  console.log(`valid ${object.kind} ${object.metadata?.name}`);
} catch (error) {
  console.error(error.message);
  process.exit(1);
}
