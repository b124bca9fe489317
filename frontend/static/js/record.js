// The record page: <wasd-recorder> and <welfare-meter>.
import "./welfare.js";
import "./recorder.js";
import {pageData} from "./api.js";

const data = pageData();
if (data.welfare?.over_cap) {
  customElements.whenDefined("wasd-recorder").then(() => {
    document.querySelector("wasd-recorder").block(
      "You have reached today's working limit; recording is closed until tomorrow.");
  });
}
